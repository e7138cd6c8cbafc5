"""What a person sees of a sea run: the report's settled statistics recomputed by hand from the
file's raw messages, every new field documented, the replay's and the figure's b_hat against the
sea's force, read back from the .rrd and the SVG."""

from __future__ import annotations

import json
import re

import msgspec
import numpy as np
import pytest
from fleetrun import ROOT, fleet, run_dir, summary, undocumented_report_fields
from rrd_read import colours_by_entity, read_component
from test_replay import DARK, LIGHT, MIN_CONTRAST, _contrast

from fleet.scenario_toml import load_scenario
from logging_tools.mcap_io import raw_messages
from logging_tools.replay import SEA_MEAN_S

pytestmark = pytest.mark.timeout(300)

SEA = ROOT / "scenarios" / "sea" / "paper_sea.toml"
DURATION = 8.0


@pytest.fixture(scope="module")
def sea_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("sea")
    fleet("run", str(SEA), "--engine", "inprocess", "--duration", str(DURATION), "--out", str(out / "runs"),
          "--quiet", "--run-name", "seaview")
    d = run_dir(out / "runs")
    fleet("replay", str(d / "run.mcap"))
    return d


def _raw(d, kind: str, sid: int) -> list[dict]:
    return [msgspec.json.decode(b) for b in raw_messages(d / "run.mcap")[f"fleet/seaview/ship/{sid}/{kind}"]]


def test_the_settled_b_hat_error_is_the_states_b_env_against_the_guidance_by_hand(sea_run):
    s = summary(sea_run)
    st = s["settled"]
    assert st["to_s"] == pytest.approx(DURATION) and st["from_s"] == pytest.approx(DURATION / 2)
    assert undocumented_report_fields(s) == []
    sc, _ = load_scenario(str(SEA))
    for row in st["ships"]:
        states = {m["step"]: m for m in _raw(sea_run, "state", row["ship"])}
        err = np.array([[abs(g["b_hat"][j] - states[g["step"]]["b_env"][j]) for j in range(3)]
                        for g in _raw(sea_run, "guidance", row["ship"]) if g["t"] >= DURATION / 2])
        assert len(err) == round(DURATION / 2 / sc.timing.dt) + 1
        for j, a in enumerate("XYN"):
            assert row["b_hat_error_mean"][a] == pytest.approx(err[:, j].mean(), rel=1e-12)
            assert row["b_hat_error_p95"][a] == pytest.approx(np.percentile(err[:, j], 95), rel=1e-12)
        assert 0 < row["formation_error_mean_m"] <= row["formation_error_p95_m"]
    text = fleet("report", str(sea_run / "run.mcap")).stdout
    assert re.search(r"settled \(the last half, 4\.0-8\.0 s\):\n  ship 1: formation error mean [\d.e-]+ m, p95 ", text)


def test_a_run_without_a_sea_has_its_settled_formation_error_and_no_b_hat_fields(tmp_path):
    fleet("run", str(ROOT / "scenarios" / "paper.toml"), "--engine", "inprocess", "--duration", "2",
          "--out", str(tmp_path), "--quiet")
    s = summary(run_dir(tmp_path))
    assert all(set(r) == {"ship", "formation_error_mean_m", "formation_error_p95_m"} for r in s["settled"]["ships"])


def test_the_replay_draws_each_ships_sea_force_as_its_trailing_mean_and_the_current(sea_run):
    rrd = sea_run / "run.rrd"
    sc, _ = load_scenario(str(SEA))
    rows = round(SEA_MEAN_S / sc.timing.dt)
    b_env = np.array([m["b_env"] for m in _raw(sea_run, "state", 2)])
    steps, v = read_component(rrd, "/disturbance/y/sea_ship2", "Scalars:scalars")
    assert steps[0] == rows - 1 and steps[-1] == round(DURATION / sc.timing.dt)
    for k in (rows - 1, rows + 37, len(b_env) - 1):  # the mean over the window behind, by hand
        i = int(np.searchsorted(steps, k))
        assert v[i, 0] == pytest.approx(b_env[k - rows + 1:k + 1, 1].mean(), rel=1e-9)
    cur = np.array([m["current"] for m in _raw(sea_run, "state", 2)])
    steps, vec = read_component(rrd, "/map/ship2/current", "Arrows2D:vectors")
    assert len(steps) > 10
    k = int(steps[-1])  # drawn (east, -north), 40 s of drift long
    assert vec[-1] == pytest.approx([40.0 * cur[k, 1], -40.0 * cur[k, 0]], rel=1e-6)


def test_the_figure_sets_b_hat_against_the_sea_force_per_axis(sea_run):
    svg = (sea_run / "run.svg").read_text()
    panels = re.findall(r'<g id="sea-(\w)" class="sea" data-x="([\d.]+)" data-y="([\d.]+)" data-w="([\d.]+)" '
                        r'data-h="([\d.]+)" data-t1="([\d.e+-]+)" data-lo="([\d.e+-]+)" data-hi="([\d.e+-]+)"', svg)
    assert [p[0] for p in panels] == ["x", "y", "N"]
    g = {m["step"]: m["b_hat"] for m in _raw(sea_run, "guidance", 3)}
    for axis, x, y, w, h, t1, lo, hi in panels:
        j = "xyN".index(axis)
        part = svg.split(f'<g id="sea-{axis}"', 1)[1].split("</g>", 1)[0]
        pts = re.search(r'class="sea-b-hat sea-b-hat-3"[^>]*points="([^"]+)"', part).group(1).split()
        px, py = map(float, pts[-1].split(","))  # the last vertex: b_hat at the end, read back
        t = float(t1) * (px - float(x)) / float(w)
        val = float(lo) + (float(y) + float(h) - py) / float(h) * (float(hi) - float(lo))
        assert t == pytest.approx(DURATION, abs=0.01)
        assert val == pytest.approx(g[round(DURATION * 100)][j], abs=0.002 * (float(hi) - float(lo)))
        assert 'class="sea-env sea-env-3"' in part
    assert json.loads((sea_run / "summary.json").read_text())["completed"]


def test_the_sea_s_colours_read_on_dark_and_light_themes(sea_run):
    cols = colours_by_entity(sea_run / "run.rrd")
    sea = {e: c for e, c in cols.items() if "/sea_" in e or e.endswith("/current")}
    assert len(sea) == 3 * 3 + 3  # each ship's three sea force series and its current
    for e, cs in sea.items():
        for c in np.unique(cs, axis=0):
            assert min(_contrast(c, DARK), _contrast(c, LIGHT)) >= MIN_CONTRAST, (e, c)


def test_the_live_view_of_a_sea_run_draws_what_the_replay_draws(tmp_path):
    """Fed every message of a sea run, the live view has the replay's entities (but the whole-run
    ones) and each of its rows is the replay's row at that step: the sea force's trailing mean, the
    current's arrow, and V with b_env."""
    from rrd_read import entity_paths
    from test_live import WHOLE_FORMATION, _every, _live_rows_are_the_replays, live_and_replay

    sc = live_and_replay(tmp_path, SEA.read_text().replace("duration = 200.0", "duration = 7.0"), "livesea")
    ents_live, ents_replay = entity_paths(tmp_path / "live.rrd"), entity_paths(tmp_path / "run.rrd")
    assert ents_live == {e for e in ents_replay if not e.startswith(WHOLE_FORMATION)} - {
        f"/map/ship{sid}/track" for sid in sc.ship_ids}
    assert {f"/disturbance/y/sea_ship{sid}" for sid in sc.ship_ids} <= ents_live
    assert {f"/map/ship{sid}/current" for sid in sc.ship_ids} <= ents_live
    assert _live_rows_are_the_replays(tmp_path / "live.rrd", tmp_path / "run.rrd", _every(sc)) > 2000
