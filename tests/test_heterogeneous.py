"""Per-ship hulls, laws and gains: the scenario's rules, a heterogeneous fleet in real processes against
the in-process engine, the recorded telemetry, the pictures, and Cybership II runs unchanged."""

from __future__ import annotations

import hashlib
import xml.etree.ElementTree as ET

import msgspec
import numpy as np
import pytest
from fleetrun import ROOT, assert_same_bytes, fleet, inprocess_bytes, run_dir, summary, undocumented_report_fields

from fleet.messages import NODE_COUNTS
from fleet.model import OTTER
from fleet.scenario import ScenarioError
from fleet.scenario_toml import load_scenario, parse_scenario, scenario_toml

MIXED = (ROOT / "scenarios" / "otter" / "mixed_fleet.toml").read_text()


def test_a_hull_without_a_sway_actuator_cannot_run_the_fully_actuated_law():
    text = MIXED.replace('model = "otter"       # runs', 'controller = "guided"\nmodel = "otter"       # runs', 1)
    with pytest.raises(ScenarioError, match=r"\$\.ships\[0\]\.controller: .*sway force.*otter"):
        parse_scenario(text)


def test_each_ship_runs_its_hulls_law_unless_told_and_its_own_gains():
    sc = parse_scenario(MIXED)
    assert [sc.controller_kind(i) for i in sc.ship_ids] == ["guided_underactuated", "guided", "guided_underactuated"]
    assert sc.controller_of(2).gains.delta_e == 1.0 and sc.controller_of(1).gains.delta_e == 2.0
    assert sc.controller_of(1).model is OTTER and sc.controller_of(1).ua.heading == "course_minus_sideslip"
    assert not sc.homogeneous
    # a Cybership II may run the underactuated law, for comparison
    one = parse_scenario(MIXED.replace('model = "cybership2"  # runs "guided", the fully actuated law',
                                       'model = "cybership2"\ncontroller = "guided_underactuated"'))
    assert one.controller_kind(2) == "guided_underactuated"


@pytest.mark.parametrize(("field", "value", "rule"), [
    ("K_u", "-1.0", r"\$\.ships\[1\]\.gains\.K_u: must be > 0"),
    ("sigma", "1.5", r"\$\.ships\[1\]\.gains\.sigma: must be in \(0, 1\]"),
    ("heading", '"sideways"', r"ships\[1\]\.gains\.heading"),
    ("nonsense", "1.0", r"nonsense"),
])
def test_a_ships_bad_gain_is_named(field, value, rule):
    text = MIXED.replace("delta_e = 1.0         # the paper's lookahead", f"{field} = {value}\ndelta_e = 1.0  #")
    with pytest.raises(ScenarioError, match=rule):
        parse_scenario(text)


@pytest.mark.parametrize("path", sorted((ROOT / "scenarios" / "otter").glob("*.toml")))
def test_the_shipped_heterogeneous_scenarios_read_back_equal(path):
    sc, _ = load_scenario(path)
    assert parse_scenario(scenario_toml(sc)) == sc


def test_cybership_ii_runs_are_unchanged_in_every_byte():
    """Every message of the first 2000 steps of the paper's case and of a thrust-limited run: the digests
    were measured with main's code at 44ca80c, before vessel models, controllers and gains per ship
    (every message but the node_counts events, which that code did not emit in-process)."""
    want = {"paper": "059719e3a39b2a166d46849bf2be7d127a9fddf3ad9c23a97447718d7dcc8b48",
            "fault_thrust_limit": "fc686aeec8fd692eb28022d71581275054de97d201e15a520c963d430294e457"}
    from launch.inprocess import run_inprocess

    for name, digest in want.items():
        h = hashlib.sha256()
        sc, _ = load_scenario(ROOT / "scenarios" / f"{name}.toml")

        def sink(k: str, b: bytes, ns: int, h=h) -> None:
            # each process's own counts, said as it leaves, joined the in-process record after the pin
            if k.endswith("/events") and msgspec.json.decode(b)["kind"] == NODE_COUNTS:
                return
            h.update(k.encode())
            h.update(b)

        run_inprocess(sc, "pin", sink, steps=2000, progress=False)
        assert h.hexdigest() == digest, name


@pytest.fixture(scope="module")
def mixed_run(tmp_path_factory):
    """The heterogeneous fleet for 10 s: a plant, three vessel processes (two Otters, a Cybership II),
    a recorder, over Zenoh, lockstep."""
    out = tmp_path_factory.mktemp("mixed")
    fleet("run", str(ROOT / "scenarios" / "otter" / "mixed_fleet.toml"), "--duration", "10", "--out", str(out),
          "--quiet")
    return run_dir(out)


@pytest.mark.timeout(600)
def test_a_heterogeneous_fleet_distributed_lockstep_equals_inprocess_byte_for_byte(mixed_run):
    sc = parse_scenario(MIXED)
    run = summary(mixed_run)["run"]
    sent = inprocess_bytes(sc, run, 1000)
    got = assert_same_bytes(mixed_run / "run.mcap", sent, run, sc.ship_ids)
    assert all(len(got[f"fleet/{run}/ship/{s}/state"]) == 1001 for s in sc.ship_ids)
    # the Otters asked only for what their propellers make; the Cybership II for sway force too
    dec = msgspec.json.Decoder()
    pr = OTTER.propellers
    for sid in (1, 3):
        g = [dec.decode(b) for b in got[f"fleet/{run}/ship/{sid}/guidance"]]
        T = np.array([x["thrust"] for x in g])
        assert T.min() >= pr.thrust_min and T.max() <= pr.thrust_max and T.max() == pr.thrust_max
        assert all(x["tau"][1] == 0.0 for x in g)
        assert all({"sideslip", "psi_cmd", "r_f", "w_hat", "U_d"} <= set(x) for x in g)
    g2 = [dec.decode(b) for b in got[f"fleet/{run}/ship/2/guidance"]]
    assert not any("sideslip" in x or "thrust" in x for x in g2)  # the fully actuated law's fields alone
    assert max(abs(x["tau"][1]) for x in g2) > 0.0


@pytest.mark.timeout(600)
def test_the_picture_draws_each_hull_to_scale_and_names_its_model(mixed_run):
    svg = ET.parse(mixed_run / "run.svg").getroot()
    ns = "{http://www.w3.org/2000/svg}"
    ids = {e.get("id"): e for e in svg.iter() if e.get("id")}
    # px per metre, times the enlargement a hull too small to see is drawn with
    scale = float(ids["map"].get("data-scale")) * float(ids["map"].get("data-hull-enlarged", "1"))
    def area(pts: np.ndarray) -> float:  # shoelace: the same whatever the heading
        x, y = pts[:, 0], pts[:, 1]
        return 0.5 * abs(float(np.dot(x, np.roll(y, 1)) - np.dot(y, np.roll(x, 1))))

    # by hand: the Otter's two pontoons 2.0 x 0.25 less their bows' corners, and the deck between;
    # Cybership II's 1.255 m hull, a rectangle with a pointed bow
    otter = 2 * (1.8 * 0.25 + 0.2 * 0.25 / 2) + 0.9 * 0.58
    cybership = 0.98 * 0.29 + 0.28 * 0.29 / 2
    for sid, want in ((1, otter), (2, cybership), (3, otter)):
        hull = [p for p in svg.iter(f"{ns}polygon") if f"hull-{sid}" in (p.get("class") or "")][-1]
        pts = np.array([[float(c) for c in xy.split(",")] for xy in hull.get("points").split()])
        assert area(pts) / scale ** 2 == pytest.approx(want, rel=0.03), sid
    rep = summary(mixed_run)  # the report names each hull and law too, every field documented
    assert [(r["ship"], r["model"], r["controller"]) for r in rep["ships"]] == [
        (1, "otter", "guided_underactuated"), (2, "cybership2", "guided"), (3, "otter", "guided_underactuated")]
    assert undocumented_report_fields(rep) == []
    legend = "".join(svg.itertext())
    assert "ship 1 otter" in legend and "ship 2 cybership2" in legend and "ship 3 otter" in legend


@pytest.mark.timeout(600)
def test_the_replay_shows_the_underactuated_telemetry_and_each_hull_to_scale(mixed_run):
    from rrd_read import entity_paths, read_component

    from logging_tools.mcap_io import read_run

    fleet("replay", str(mixed_run / "run.mcap"))
    rrd = mixed_run / "run.rrd"
    data = read_run(mixed_run / "run.mcap")
    ents = entity_paths(rrd)
    for sid in (1, 3):  # the Otters: sideslip, heading reference and command, observer, as recorded
        n, g = f"ship{sid}", data.ships[sid].guidance
        steps, beta = read_component(rrd, f"/underactuated/sideslip/{n}", "Scalars:scalars")
        assert np.array_equal(steps, g["step"]) and np.array_equal(beta[:, 0], g["sideslip"])
        _, head = read_component(rrd, f"/underactuated/heading/{n}", "Scalars:scalars")
        assert np.array_equal(head, np.column_stack([g["psi_d"], g["psi_cmd"]]))
        _, w = read_component(rrd, f"/underactuated/w_hat/{n}", "Scalars:scalars")
        assert np.array_equal(w[:, 0], g["w_hat"])
    assert not any(e.endswith("/ship2") and e.startswith("/underactuated") for e in ents)
    for sid, outline in ((1, OTTER.outline), (2, ((0.63, 0.0), (0.35, 0.145), (-0.63, 0.145), (-0.63, -0.145),
                                                  (0.35, -0.145), (0.63, 0.0)))):
        _, strips = read_component(rrd, f"/map/ship{sid}/hull", "LineStrips2D:strips")
        first = np.array([np.asarray(pt, dtype=float) for pt in strips[0]])  # (east, -north) of the outline, step 0
        s0 = data.ships[sid].eta[0]
        c, s = np.cos(s0[2]), np.sin(s0[2])
        body = np.array(outline)
        want = np.column_stack([s0[1] + s * body[:, 0] + c * body[:, 1], -(s0[0] + c * body[:, 0] - s * body[:, 1])])
        assert np.allclose(first, want, atol=1e-4), sid
