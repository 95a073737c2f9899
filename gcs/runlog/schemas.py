"""JSON-schema definitions of every channel :mod:`gcs.runlog.writer` writes.

Two kinds:

* **Foxglove well-known types** (``foxglove.PoseInFrame``, ``foxglove.LocationFix``,
  ``foxglove.Log``, ``foxglove.FrameTransforms``, ``foxglove.SceneUpdate``). Foxglove recognises
  a JSON channel by its *schema name*; the schema data only has to describe the messages. These
  are the project's own definitions of the subset of fields we write (the official schemas in
  ``shared/foxglove-schemas`` are reference data and are not copied here); the tests check that
  every message we write validates against the official ones.
* **Our own types** (``gcs.VehicleState``, ``gcs.DmpcStep`` ...), documented field by field with
  frames and units.

Times are ``{"sec", "nsec"}`` objects (Foxglove's ``time``), from the vehicle telemetry time.
"""

from __future__ import annotations

from typing import Any

_NUM = {"type": "number"}
_INT = {"type": "integer"}
_STR = {"type": "string"}
_BOOL = {"type": "boolean"}


def _obj(title: str | None, props: dict[str, Any], required: list[str] | None = None,
         description: str = "", extra: bool = True) -> dict[str, Any]:
    o: dict[str, Any] = {"type": "object", "properties": props,
                         "required": list(props) if required is None else required}
    if title:
        o["title"] = title
    if description:
        o["description"] = description
    if not extra:
        o["additionalProperties"] = False
    return o


TIME = _obj("time", {"sec": {"type": "integer", "minimum": 0},
                     "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
            description="Timestamp: vehicle telemetry time, seconds and nanoseconds")
DURATION = _obj("duration", {"sec": _INT, "nsec": {"type": "integer", "minimum": 0,
                                                   "maximum": 999_999_999}})
VECTOR3 = _obj("foxglove.Vector3", {"x": _NUM, "y": _NUM, "z": _NUM})
POINT3 = _obj("foxglove.Point3", {"x": _NUM, "y": _NUM, "z": _NUM})
QUATERNION = _obj("foxglove.Quaternion", {"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM})
POSE = _obj("foxglove.Pose", {"position": VECTOR3, "orientation": QUATERNION})
COLOR = _obj("foxglove.Color", {"r": _NUM, "g": _NUM, "b": _NUM, "a": _NUM})
KEY_VALUE = _obj("foxglove.KeyValuePair", {"key": _STR, "value": _STR})


def _arr(items: dict[str, Any], n: int | None = None) -> dict[str, Any]:
    a: dict[str, Any] = {"type": "array", "items": items}
    if n is not None:
        a["minItems"] = a["maxItems"] = n
    return a


VEC3_ARRAY = _arr(_NUM, 3)  #: ``[x, y, z]`` in our own messages
VEC3_LIST = _arr(VEC3_ARRAY)  #: ``[[x, y, z], ...]``

POSE_IN_FRAME = _obj("foxglove.PoseInFrame", {
    "timestamp": TIME, "frame_id": _STR, "pose": POSE},
    description="Vehicle position in the fleet ENU frame (x east, y north, z up) [m]")

LOCATION_FIX = _obj("foxglove.LocationFix", {
    "timestamp": TIME, "frame_id": _STR,
    "latitude": _NUM, "longitude": _NUM, "altitude": _NUM,
    "position_covariance": _arr(_NUM, 9),
    "position_covariance_type": {"type": "integer", "enum": [0, 1, 2, 3]},
    "velocity": VECTOR3},
    required=["timestamp", "frame_id", "latitude", "longitude", "altitude",
              "position_covariance", "position_covariance_type"],
    description="Geodetic position: latitude/longitude [deg], altitude AMSL [m]; velocity ENU [m/s]")

LOG = _obj("foxglove.Log", {
    "timestamp": TIME, "level": {"type": "integer", "enum": [0, 1, 2, 3, 4, 5]},
    "message": _STR, "name": _STR, "file": _STR, "line": {"type": "integer", "minimum": 0}},
    description="Phase changes, warnings and errors of the run")

FRAME_TRANSFORM = _obj("foxglove.FrameTransform", {
    "timestamp": TIME, "parent_frame_id": _STR, "child_frame_id": _STR,
    "translation": VECTOR3, "rotation": QUATERNION})
FRAME_TRANSFORMS = _obj("foxglove.FrameTransforms", {"transforms": _arr(FRAME_TRANSFORM)})

SPHERE = _obj("foxglove.SpherePrimitive", {"pose": POSE, "size": VECTOR3, "color": COLOR})
LINE = _obj("foxglove.LinePrimitive", {
    "type": {"type": "integer", "enum": [0, 1, 2]}, "pose": POSE, "thickness": _NUM,
    "scale_invariant": _BOOL, "points": _arr(POINT3), "color": COLOR, "colors": _arr(COLOR),
    "indices": _arr({"type": "integer", "minimum": 0})})
TEXT = _obj("foxglove.TextPrimitive", {
    "pose": POSE, "billboard": _BOOL, "font_size": _NUM, "scale_invariant": _BOOL,
    "color": COLOR, "text": _STR})
_EMPTY = {"type": "array", "maxItems": 0}  # primitive kinds we never write
SCENE_ENTITY = _obj("foxglove.SceneEntity", {
    "timestamp": TIME, "frame_id": _STR, "id": _STR, "lifetime": DURATION,
    "frame_locked": _BOOL, "metadata": _arr(KEY_VALUE), "arrows": _EMPTY, "cubes": _EMPTY,
    "spheres": _arr(SPHERE), "cylinders": _EMPTY, "lines": _arr(LINE), "triangles": _EMPTY,
    "texts": _arr(TEXT), "models": _EMPTY})
SCENE_ENTITY_DELETION = _obj("foxglove.SceneEntityDeletion", {
    "timestamp": TIME, "type": {"type": "integer", "enum": [0, 1]}, "id": _STR})
SCENE_UPDATE = _obj("foxglove.SceneUpdate", {
    "deletions": _arr(SCENE_ENTITY_DELETION), "entities": _arr(SCENE_ENTITY)},
    description="Vehicles as spheres of radius r_min and their predicted paths")

# --- our own channels ---------------------------------------------------------------------

VEHICLE_STATE = _obj("gcs.VehicleState", {
    "timestamp": TIME, "vehicle_id": _INT,
    "vel_enu_mps": VEC3_ARRAY, "mode": _STR, "armed": _BOOL},
    description="Vehicle state from telemetry: velocity in the fleet ENU frame [m/s], flight "
                "mode name, armed flag; extra telemetry fields may follow")

SETPOINT = _obj("gcs.Setpoint", {
    "timestamp": TIME, "vehicle_id": _INT,
    "pos_enu_m": VEC3_ARRAY, "vel_enu_mps": VEC3_ARRAY, "accel_enu_mps2": VEC3_ARRAY, "plan_t_s": _NUM},
    required=["timestamp", "vehicle_id", "pos_enu_m", "vel_enu_mps"],
    description="Position [m] + velocity [m/s] (+ acceleration feed-forward [m/s²]) setpoint sent to "
                "the vehicle, fleet ENU frame; plan_t_s: mission time [s] of the plan state it samples")

DMPC_STEP = _obj("gcs.DmpcStep", {
    "timestamp": TIME, "vehicle_id": _INT, "status": _STR,
    "solve_ms": _NUM, "build_ms": _NUM, "iterations": _INT,
    "active_constraints": _arr(_INT), "slack": _arr(_NUM), "lateness_ms": _NUM,
    "t0_s": _NUM, "pred_pos_enu_m": VEC3_LIST},
    required=["timestamp", "vehicle_id", "status"],
    description="One DMPC step (core.dmpc.MpcStep.to_dict()): status 'solved' or 'fallback-*', "
                "solve/build time [ms], solver iterations, neighbour ids with an active "
                "collision constraint (eq. 45), their slack values, loop lateness [ms], "
                "predicted positions [m, fleet ENU] at t0_s + k*h_s")

PREDICTION = _obj("gcs.Prediction", {
    "timestamp": TIME, "vehicle_id": _INT, "t0_s": _NUM, "h_s": _NUM,
    "pos_enu_m": VEC3_LIST, "vel_enu_mps": {"anyOf": [VEC3_LIST, {"type": "null"}]}},
    required=["timestamp", "vehicle_id", "t0_s", "h_s", "pos_enu_m"],
    description="Predicted trajectory broadcast to the neighbours: positions [m, fleet ENU] "
                "at t0_s + k*h_s [s]")

UDP_STATS = _obj("gcs.UdpStats", {
    "timestamp": TIME, "vehicle_id": _INT,
    "received": {"type": "integer", "minimum": 0},
    "dropped": {"type": "object", "additionalProperties": {"type": "integer", "minimum": 0}},
    "dropped_total": {"type": "integer", "minimum": 0},
    "age_ms": {"type": "object", "additionalProperties": _arr(_NUM)}},
    description="Prediction exchange counters of one agent, cumulative since the start: "
                "datagrams received, dropped by reason; age_ms: per sending peer id, the ages "
                "[ms] of predictions received since the previous report")

ASSIGNMENT = _obj("gcs.Assignment", {
    "timestamp": TIME, "method": _STR, "assignment": _arr(_INT),
    "d_sum_m": _NUM, "t_max_s": _NUM, "crossings": _INT, "cost": _NUM,
    "start_enu_m": VEC3_LIST, "goal_enu_m": VEC3_LIST},
    required=["timestamp", "method", "assignment"],
    description="Target assignment: assignment[i] = index of the goal-formation slot of "
                "vehicle i; start_enu_m = live start positions it was computed on, goal_enu_m "
                "= goal formation points [m, fleet ENU]; sum of distances [m], max time [s], "
                "trajectory crossings, cost (paper §2)")

GOALS = _obj("gcs.Goals", {"timestamp": TIME, "goal_enu_m": VEC3_LIST},
             description="Goal position of each vehicle (index = vehicle id) [m, fleet ENU]")

LEG = _obj("gcs.Leg", {"timestamp": TIME, "index": _INT, "name": _STR, "edge": _STR, "t_start_s": _NUM},
           required=["timestamp", "index", "name", "edge"],
           description="A mission leg begins (edge 'start': the goals were sent) or ends (edge 'end': "
                       "every vehicle held its goal; with the leg's figures); t_start_s: mission time "
                       "its goals were sent [s]")

#: schema name -> JSON schema (dict). Names starting with ``foxglove.`` are Foxglove types.
SCHEMAS: dict[str, dict[str, Any]] = {s["title"]: s for s in (
    POSE_IN_FRAME, LOCATION_FIX, LOG, FRAME_TRANSFORMS, SCENE_UPDATE,
    VEHICLE_STATE, SETPOINT, DMPC_STEP, PREDICTION, UDP_STATS, ASSIGNMENT, GOALS, LEG)}
