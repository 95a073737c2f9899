"""Formations: the paper's exact sets, generated letters and shapes, files, validation, CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from core.errors import FormationError
from core.formation import FormationLibrary, glyph_points
from core.formation import resolve_formation as core_resolve
from gcs.catalog import library, resolve_formation
from gcs.cli.main import app

runner = CliRunner()


def _nearest(p: np.ndarray) -> np.ndarray:
    d = np.linalg.norm(p[:, None] - p[None], axis=2)
    d[np.diag_indices_from(d)] = np.inf
    return d.min(axis=1)


def test_paper_m_and_a_are_the_section_4_4_sets():
    m = resolve_formation("M")
    a = resolve_formation("A")
    assert m.n == a.n == 13
    assert np.all(m.points_enu_m[:, 2] == 10) and np.all(a.points_enu_m[:, 2] == 50)
    assert m.points_enu_m[11].tolist() == [6, 8, 10]  # UAV 12 as printed in the paper
    assert a.points_enu_m[5].tolist() == [80, 75, 50]
    assert _nearest(m.points_enu_m).min() == pytest.approx(2.0)  # (6,6) and (6,8)


def test_table1_sets_scale_with_k_tight():
    n10 = resolve_formation("paper-N", k_tight=10).points_enu_m
    n2 = resolve_formation("paper-N", k_tight=2).points_enu_m
    assert n10[5].tolist() == [120, 100, 160]
    np.testing.assert_allclose(n10 / 10, n2 / 2)


@pytest.mark.parametrize("glyph", list("ABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789"))
@pytest.mark.parametrize("n", [2, 7, 13, 40])
def test_generated_glyphs_have_n_distinct_well_spaced_points(glyph, n):
    f = resolve_formation(f"letter-{glyph}", n, spacing_m=4.0)
    assert f.n == n
    near = _nearest(f.points_enu_m)
    assert near.min() >= 1.5  # never below the default r_min
    if n >= 7:
        assert np.median(near) == pytest.approx(4.0, rel=0.05)


def test_points_are_evenly_spaced_along_a_single_stroke():
    p = glyph_points(library().glyphs["L"], 9)  # (0,6)->(0,0)->(4,0): length 10, corner carries a point
    steps = np.linalg.norm(np.diff(p, axis=0), axis=1)
    assert p[0].tolist() == [0, 6] and p[-1].tolist() == [4, 0]
    assert [0.0, 0.0] in p.tolist()
    assert steps.max() - steps.min() < 0.6


def test_vertical_plane_altitude_and_origin():
    f = resolve_formation("T", 10, plane="vertical", altitude_m=20, origin_enu_m=(5, 7, 0))
    assert np.all(f.points_enu_m[:, 1] == 7)
    assert f.points_enu_m[:, 2].min() == pytest.approx(20)
    assert f.points_enu_m[:, 0].min() == pytest.approx(5)


def test_m_with_other_count_is_generated_from_strokes():
    f = resolve_formation("M", 8)
    assert f.n == 8
    assert not np.allclose(f.points_enu_m, resolve_formation("M").points_enu_m[:8])


@pytest.mark.parametrize("shape", ["line", "grid", "circle"])
def test_shapes_have_requested_spacing(shape):
    f = resolve_formation(shape, 9, spacing_m=3.0, altitude_m=15)
    assert f.n == 9
    assert _nearest(f.points_enu_m).min() == pytest.approx(3.0)
    assert np.all(f.points_enu_m[:, 2] == 15)


def test_json_and_toml_files(tmp_path):
    pts = [[0, 0, 5], [3, 0, 5], [0, 3, 5]]
    j = tmp_path / "f.json"
    j.write_text(json.dumps({"points_enu_m": pts}))
    t = tmp_path / "f.toml"
    t.write_text("points_enu_m = [[0, 0, 5], [3, 0, 5], [0, 3, 5]]\n")
    assert resolve_formation(str(j)).points_enu_m.tolist() == pts
    assert resolve_formation(str(t)).points_enu_m.tolist() == pts
    assert resolve_formation(str(j), 2).n == 2


@pytest.mark.parametrize(
    "content, message",
    [
        ('{"points_enu_m": [[0, 0, 1], [NaN, 0, 1]]}', "not finite"),
        ('{"points_enu_m": [[0, 0, 1], [Infinity, 0, 1]]}', "not finite"),
        ('{"points_enu_m": [[0, 0, 1], [0.5, 0, 1]]}', "closer than the minimum spacing"),
        ('{"points": []}', 'missing "points_enu_m"'),
        ('{"points_enu_m": [[0, 0]]}', "list of [x, y, z]"),
        ("not json", "not valid JSON"),
    ],
)
def test_bad_files_are_rejected_naming_file_and_problem(tmp_path, content, message):
    path = tmp_path / "bad.json"
    path.write_text(content)
    with pytest.raises(FormationError) as exc:
        resolve_formation(str(path))
    assert str(path) in str(exc.value) and message in str(exc.value)


def test_file_with_fewer_points_than_vehicles(tmp_path):
    path = tmp_path / "two.json"
    path.write_text('{"points_enu_m": [[0, 0, 1], [5, 0, 1]]}')
    with pytest.raises(FormationError, match="fewer than the 3 vehicles"):
        resolve_formation(str(path), 3)


def test_cli_list_and_show_json():
    r = runner.invoke(app, ["formations"])
    assert r.exit_code == 0 and "paper-N" in r.output
    r = runner.invoke(app, ["formations", "show", "A", "--json"])
    assert r.exit_code == 0
    data = json.loads(r.output)
    assert data["name"] == "A" and len(data["points_enu_m"]) == 13


def test_cli_show_json_round_trips_as_a_formation_file(tmp_path):
    r = runner.invoke(app, ["formations", "show", "W", "-n", "9", "--json"])
    path = tmp_path / "w.json"
    path.write_text(r.output)
    r2 = runner.invoke(app, ["formations", "show", str(path), "--json"])
    assert json.loads(r2.output)["points_enu_m"] == json.loads(r.output)["points_enu_m"]


def test_cli_plot_writes_png(tmp_path):
    out = tmp_path / "m.png"
    r = runner.invoke(app, ["formations", "show", "M", "--plot", str(out)])
    assert r.exit_code == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_unknown_name_lists_known_ones_exit_2():
    r = runner.invoke(app, ["formations", "show", "nonsense"])
    assert r.exit_code == 2
    assert "unknown formation 'nonsense'" in r.output and "paper-N" in r.output
    assert "Traceback" not in r.output


def test_known_name_wins_over_a_file_of_that_name_in_cwd(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "M").write_text('{"points_enu_m": [[0, 0, 5], [4, 0, 5]]}')
    paper_m = resolve_formation("M")
    assert paper_m.n == 13 and paper_m.points_enu_m[11].tolist() == [6, 8, 10]
    r = runner.invoke(app, ["formations", "show", "M", "--json"])
    assert r.exit_code == 0 and json.loads(r.output)["points_enu_m"] == paper_m.points_enu_m.tolist()
    assert resolve_formation("./M").points_enu_m.tolist() == [[0, 0, 5], [4, 0, 5]]
    r = runner.invoke(app, ["formations", "show", "./M", "--json"])
    assert r.exit_code == 0 and len(json.loads(r.output)["points_enu_m"]) == 2


def test_bare_unknown_name_that_is_a_file_is_read(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "myset").write_text('{"points_enu_m": [[0, 0, 5], [4, 0, 5]]}')
    assert resolve_formation("myset").n == 2


def test_core_resolution_takes_its_data_as_arguments():
    lib = FormationLibrary(
        paper_sets={"two": {"points_enu_m": [[0, 0, 1], [3, 0, 1]]}},
        glyphs={"I": [{"v": [[0, 0], [0, 6]]}]},
    )
    assert core_resolve("two", library=lib).n == 2
    assert core_resolve("I", 4, library=lib).n == 4
    f = core_resolve("x.json", library=lib, file_data={"points_enu_m": [[0, 0, 1], [5, 0, 1]]})
    assert f.name == "x.json" and f.n == 2
    with pytest.raises(FormationError, match="unknown formation 'M'"):
        core_resolve("M", library=lib)


def test_missing_shipped_data_file_is_one_line_error(tmp_path, monkeypatch):
    from gcs import catalog

    monkeypatch.setattr(catalog, "missions_dir", lambda: tmp_path)
    catalog.library.cache_clear()
    try:
        r = runner.invoke(app, ["formations", "show", "M"])
        assert r.exit_code == 2 and "Traceback" not in r.output
        assert str(tmp_path / "formations" / "paper.toml") in r.output
        r = runner.invoke(app, ["formations"])
        assert r.exit_code == 2 and "paper.toml" in r.output
    finally:
        catalog.library.cache_clear()
