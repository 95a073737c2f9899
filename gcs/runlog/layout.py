"""The Foxglove layout that shows a run: built from the topics :mod:`gcs.runlog.writer` writes.

Panels: a 3D view of the fleet (``/fleet/scene``: vehicles as r_min ellipsoids with their
predicted paths, ``/tf`` frames, in ``fleet_enu``), a Map (every ``/vehicle/<i>/gps``,
foxglove.LocationFix), two Plots (altitude [m] and DMPC solve time [ms] per vehicle) and a Log
of ``/fleet/events``. It opens a live run (``gcs transform --live``) and a recorded MCAP alike.

The shipped file (:func:`layout_path`, package data) is ``foxglove_layout(13)``, the default
fleet; ``gcs live layout -n N -o FILE`` writes one for another fleet size. The format is the one
Foxglove exports and imports (Layouts → Import from file): ``configById`` (panel id
``<type>!<name>`` → its configuration) and ``layout`` (a tree of splits over panel ids).
"""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path
from typing import Any

from gcs.runlog.writer import (FLEET_FRAME, TOPIC_DMPC, TOPIC_EVENTS, TOPIC_GPS, TOPIC_POSE,
                               TOPIC_SCENE, TOPIC_TF, vehicle_topic)

LAYOUT_FILE = "foxglove-layout.json"  #: in the package gcs.runlog
SHIPPED_VEHICLES = 13  #: vehicles the shipped layout plots (the paper's M → A)

_3D, _MAP, _ALT, _SOLVE, _LOG = "3D!fleet", "map!fleet", "Plot!altitude", "Plot!solve", "RosOut!events"


def layout_path() -> Path:
    """Path of the shipped layout file (inside the installed package)."""
    return Path(str(resources.files("gcs.runlog") / LAYOUT_FILE))


def _plot(title: str, paths: list[tuple[str, str]]) -> dict[str, Any]:
    return {
        "foxglovePanelTitle": title,
        # receiveTime = the message's log time: the mission clock, as in the MCAP
        "paths": [{"value": v, "label": label, "enabled": True, "timestampMethod": "receiveTime"}
                  for v, label in paths],
        "showXAxisLabels": True, "showYAxisLabels": True, "showLegend": True,
        "legendDisplay": "floating", "showPlotValuesInLegend": False, "isSynced": True,
        "xAxisVal": "timestamp", "followingViewWidth": 60, "sidebarDimension": 240,
    }


def foxglove_layout(n_vehicles: int = SHIPPED_VEHICLES) -> dict[str, Any]:
    """The layout for a fleet of ``n_vehicles`` (vehicle ids 0..n-1), as a JSON-able dict."""
    ids = range(int(n_vehicles))
    alt = [(f"{vehicle_topic(TOPIC_POSE, i)}.pose.position.z", str(i)) for i in ids]
    solve = [(f"{vehicle_topic(TOPIC_DMPC, i)}.solve_ms", str(i)) for i in ids]
    config: dict[str, Any] = {
        _3D: {
            "foxglovePanelTitle": "fleet (fleet ENU, m): r_min ellipsoids, predicted paths",
            "followMode": "follow-none", "followTf": FLEET_FRAME,
            "cameraState": {"distance": 90, "perspective": True, "phi": 55, "thetaOffset": 30,
                            "target": [0, 0, 10], "targetOffset": [0, 0, 0],
                            "targetOrientation": [0, 0, 0, 1], "fovy": 45, "near": 0.5, "far": 5000},
            "scene": {"enableStats": False, "transforms": {"showLabel": True, "axisScale": 1.0}},
            "transforms": {},
            "topics": {TOPIC_SCENE: {"visible": True}, TOPIC_TF: {"visible": True}},
            "layers": {"grid": {"visible": True, "frameLocked": True, "label": "Grid (10 m)",
                                "instanceId": "grid", "layerId": "foxglove.Grid", "frameId": FLEET_FRAME,
                                "size": 200, "divisions": 20, "lineWidth": 1, "color": "#248eff55",
                                "position": [0, 0, 0], "rotation": [0, 0, 0]}},
            "publish": {"type": "point", "poseTopic": "/move_base_simple/goal",
                        "pointTopic": "/clicked_point", "poseEstimateTopic": "/initialpose",
                        "poseEstimateXDeviation": 0.5, "poseEstimateYDeviation": 0.5,
                        "poseEstimateThetaDeviation": 0.26179939},
            "imageMode": {},
        },
        _MAP: {
            "foxglovePanelTitle": "map (every /vehicle/<i>/gps)",
            "layer": "map", "zoomLevel": 19, "disabledTopics": [], "topicColors": {},
            "followTopic": vehicle_topic(TOPIC_GPS, 0) if n_vehicles else "",
        },
        _ALT: _plot("altitude [m, fleet ENU z]", alt),
        _SOLVE: _plot("DMPC QP solve [ms]", solve),
        _LOG: {"foxglovePanelTitle": "events (phases, warnings, losses)", "searchTerms": [],
               "minLogLevel": 1, "topicToRender": TOPIC_EVENTS},
    }
    return {
        "configById": config,
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1},
        "layout": {
            "direction": "row", "splitPercentage": 55, "first": _3D,
            "second": {
                "direction": "column", "splitPercentage": 38, "first": _MAP,
                "second": {
                    "direction": "column", "splitPercentage": 65,
                    "first": {"direction": "row", "splitPercentage": 50, "first": _ALT, "second": _SOLVE},
                    "second": _LOG,
                },
            },
        },
    }


def layout_json(n_vehicles: int = SHIPPED_VEHICLES) -> str:
    """:func:`foxglove_layout` as the text of a layout file (indented, newline at the end)."""
    return json.dumps(foxglove_layout(n_vehicles), indent=2, ensure_ascii=False) + "\n"


def panel_topics(layout: dict[str, Any]) -> set[str]:
    """Every topic a layout's panels name (plot paths cut at the first ``.``), for checks."""
    out: set[str] = set()
    for cfg in layout["configById"].values():
        out.update(cfg.get("topics", {}))
        out.update(p["value"].split(".", 1)[0] for p in cfg.get("paths", ()))
        for key in ("topicToRender", "followTopic"):
            if cfg.get(key):
                out.add(cfg[key])
    return out
