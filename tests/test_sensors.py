"""The sensors in the vessel machine (fleet.vessel_machine.Measuring, docs/sea.md): the noise a long
draw shows has the configured standard deviations, per ship; a sample is held (or dead-reckoned) exactly
between updates; a dropout holds for exactly its steps; the draws are a function of seed, ship and step
(grouping, a late start); with zero noise at every step the law reads the truth and commands exactly
what it commands without sensors; and distributed lockstep equals in-process in every byte with the
sensors on, a dropout and a restart."""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest
from fleetrun import PAPER, ROOT, fleet, inprocess_bytes, paper_scenario, run_dir, summary, undocumented_report_fields

from fleet import messages as m
from fleet.faults import fault_step
from fleet.scenario_toml import load_scenario, parse_scenario
from fleet.vessel_machine import Measuring
from logging_tools.mcap_io import raw_messages, read_run
from logging_tools.replay import write_rrd

pytestmark = pytest.mark.timeout(120)

SENSORS = "\n[sensors]\nseed = 3\nposition_sigma = 0.05\nheading_sigma = 0.02\nvelocity_sigma = 0.01\n" \
          "yaw_rate_sigma = 0.004\n"


def scenario(extra: str, duration: float = 200.0):
    return parse_scenario(PAPER.replace("duration = 200.0", f"duration = {duration}") + extra)


def truth(step: int, sid: int) -> tuple[tuple, tuple]:
    """A made-up true state that moves with the step (any will do: the sensors only read it)."""
    t = 0.01 * step
    return (sid + 0.3 * t, -2.0 * sid + 0.1 * t * t, math.sin(0.5 * t + sid)), (0.3 + 0.01 * t, -0.02 * sid, 0.05)


def states(step: int, ships: list[int]) -> list[m.ShipState]:
    return [m.ShipState(m.SCHEMA_VERSION, sid, step, 0.01 * step, *truth(step, sid)) for sid in ships]


def measured(sc, ships: list[int], steps: range) -> dict[int, np.ndarray]:
    """step -> (n, 6) of what the law reads (eta, nu per ship)."""
    s = Measuring(sc, ships)
    return {k: np.array([st.eta + st.nu for st in s.states(states(k, ships))]) for k in steps}


def test_a_long_draw_has_the_configured_standard_deviations_per_ship():
    """20000 samples: each component's sample std within 4 standard errors (sigma / sqrt(2N)) of its
    sigma; ship 2's position its own, the rest the fleet's; the means near zero."""
    sc = scenario(SENSORS + "\n[[sensors.ships]]\nid = 2\nposition_sigma = 0.2\n")
    n = 20000
    got = measured(sc, [1, 2, 3], range(n))
    err = np.array([got[k] - np.array([sum(truth(k, s), ()) for s in (1, 2, 3)]) for k in range(n)])
    err[:, :, 2] = (err[:, :, 2] + math.pi) % (2 * math.pi) - math.pi
    for i, sid in enumerate((1, 2, 3)):
        pos = 0.2 if sid == 2 else 0.05
        for j, sigma in enumerate((pos, pos, 0.02, 0.01, 0.01, 0.004)):
            e = err[:, i, j]
            assert abs(e.std() - sigma) < 4 * sigma / math.sqrt(2 * n), (sid, j, e.std(), sigma)
            assert abs(e.mean()) < 4 * sigma / math.sqrt(n), (sid, j, e.mean())
        # and the components are independent of one another
        assert abs(np.corrcoef(err[:, i, 0], err[:, i, 1])[0, 1]) < 4 / math.sqrt(n)


def test_a_sample_is_held_exactly_between_updates_and_dead_reckoned_by_hand():
    """rate_hz = 20 at dt = 0.01: a sample every 5 steps. Noise-free, "hold" reads the state of the
    last sample step exactly; "dead_reckon" that state carried forward at its own velocity, computed
    here by hand."""
    sc = scenario("\n[sensors]\nrate_hz = 20.0\n")
    got = measured(sc, [1, 4], range(40))
    for k in range(40):
        ks = k - k % 5
        want = np.array([sum(truth(ks, s), ()) for s in (1, 4)])
        assert np.array_equal(got[k], want), k
    sc = scenario('\n[sensors]\nrate_hz = 20.0\nbetween = "dead_reckon"\n')
    got = measured(sc, [1], range(40))
    for k in range(40):
        ks = k - k % 5
        (x, y, psi), (u, v, r) = truth(ks, 1)
        a = (k - ks) * 0.01
        want = (x + a * (math.cos(psi) * u - math.sin(psi) * v), y + a * (math.sin(psi) * u + math.cos(psi) * v),
                (psi + a * r + math.pi) % (2 * math.pi) - math.pi, u, v, r)
        assert np.allclose(got[k][0], want, rtol=0, atol=1e-12), k


def test_a_dropout_holds_for_exactly_its_steps_and_shifts_no_later_noise():
    """A dropout over [0.205, 0.305) s lands on steps 21 .. 30 (the nearest step of each end): over
    those ship 1 reads step 20's sample, ship 2 is untouched, and from step 31 on ship 1's
    measurements are those of the run without the dropout (the dropped samples were still drawn)."""
    drop = '\n[[faults]]\nkind = "measurement_dropout"\nship = 1\nt = 0.205\nduration = 0.1\n'
    first, end = fault_step(0.205, 0.01), fault_step(0.305, 0.01)
    assert (first, end) == (21, 31)  # k dt - dt/2 <= t < k dt + dt/2, by hand
    with_drop = measured(scenario(SENSORS + drop), [1, 2], range(60))
    without = measured(scenario(SENSORS), [1, 2], range(60))
    for k in range(60):
        if first <= k < end:
            assert np.array_equal(with_drop[k][0], without[first - 1][0]), k
        else:
            assert np.array_equal(with_drop[k][0], without[k][0]), k
        assert np.array_equal(with_drop[k][1], without[k][1]), k
    assert not np.array_equal(without[first][0], without[first - 1][0])


def test_draws_depend_on_seed_ship_and_step_only():
    """The same seed reproduces; another changes every ship; a ship alone reads what it reads in a
    group; a vessel that starts at step 37 (a restart) reads from its first sample step on what one
    that ran from step 0 reads (rate 20 Hz, hold)."""
    sc = scenario(SENSORS + "rate_hz = 20.0\n")
    a, b = measured(sc, [1, 2, 3], range(100)), measured(sc, [1, 2, 3], range(100))
    assert all(np.array_equal(a[k], b[k]) for k in a)
    other = measured(scenario(SENSORS.replace("seed = 3", "seed = 4") + "rate_hz = 20.0\n"), [1, 2, 3], range(100))
    assert all(not np.array_equal(a[k][i], other[k][i]) for k in a for i in range(3))
    alone = measured(sc, [2], range(100))
    assert all(np.array_equal(alone[k][0], a[k][1]) for k in a)
    late = measured(sc, [3], range(37, 100))
    assert all(np.array_equal(late[k][0], a[k][2]) for k in range(40, 100))
    assert not np.array_equal(late[37][0], a[37][2])  # its first reading is a fresh measurement of step 37


def test_noise_free_sensors_at_every_step_command_exactly_what_no_sensors_does():
    """Zero sigmas, a sample every step: the law reads the truth, so every command is bit for bit the
    run without `[sensors]`'s, and the guidance only adds what the law read (the state's eta, nu)."""
    sc0, sc1 = scenario("", 3.0), scenario("\n[sensors]\nseed = 9\n", 3.0)
    a, b = inprocess_bytes(sc0, "r"), inprocess_bytes(sc1, "r")
    dec = msgspec.json.Decoder()
    for sid in sc0.ship_ids:
        key = f"fleet/r/ship/{sid}/"
        assert a[key + "cmd"] == b[key + "cmd"] and a[key + "state"] == b[key + "state"]
        for g0, g1, st in zip(a[key + "guidance"], b[key + "guidance"], a[key + "state"], strict=True):
            g0, g1, st = dec.decode(g0), dec.decode(g1), dec.decode(st)
            assert (g1.pop("eta_measured"), g1.pop("nu_measured")) == (st["eta"], st["nu"])
            assert g1 == g0


@pytest.mark.timeout(600)
def test_distributed_lockstep_equals_inprocess_in_every_byte_with_sensors_a_dropout_and_a_restart(tmp_path):
    """scenarios/sea/sensors.toml (noise, 20 Hz dead-reckoned, ship 1's dropout moved to 1 s) in
    scenarios/sea/paper_sea.toml's sea (every model on) for 3 s, with ship 3 killed at 1 s and
    restarted at 2 s: every state, command and guidance message equal."""
    text = (ROOT / "scenarios" / "sea" / "sensors.toml").read_text().replace("t = 20.0", "t = 1.0")
    sea = (ROOT / "scenarios" / "sea" / "paper_sea.toml").read_text()
    text += "\n" + sea[sea.index("\n[sea]\n"):]
    text += '\n[[faults]]\nkind = "kill"\nship = 3\nt = 1.0\n\n[[faults]]\nkind = "restart"\nship = 3\nt = 2.0\n'
    f = paper_scenario(tmp_path, 3.0, name="sensed", base=text.replace('name = "sensors"', 'name = "paper"'))
    sc = parse_scenario(open(f).read())
    fleet("run", f, "--out", str(tmp_path / "runs"), "--quiet", "--run-name", "sensed")
    got = raw_messages(run_dir(tmp_path / "runs") / "run.mcap")
    sent = inprocess_bytes(sc, "sensed")
    for sid in sc.ship_ids:
        for kind in ("state", "cmd", "guidance"):
            key = f"fleet/sensed/ship/{sid}/{kind}"
            assert got.get(key) == sent.get(key), key
    assert "b_env" in msgspec.json.decode(sent["fleet/sensed/ship/1/state"][-1])  # the sea was on
    g = [msgspec.json.decode(b) for b in sent["fleet/sensed/ship/1/guidance"]]
    assert all("eta_measured" in x for x in g) and len(g) == 301
    drop = range(fault_step(1.0, 0.01), fault_step(2.0, 0.01))
    assert len({tuple(g[k]["nu_measured"]) for k in drop}) == 1  # dead-reckoned from one held sample


def test_the_shipped_sensor_scenario_loads():
    sc, _ = load_scenario(ROOT / "scenarios" / "sea" / "sensors.toml")
    assert sc.sensors is not None and sc.sensors.rate_hz == 20.0


def test_the_report_says_the_sensors_and_the_replay_draws_truth_against_measurement(tmp_path):
    """A 2 s in-process run of the shipped scenario (dropout moved to 1 s): the report's JSON has the
    `[sensors]` table and nothing undocumented, its text says it in one line; the replay draws each
    ship's measured position on the map and its true and measured heading, from the recorded file
    (at a sample step the measured heading is the true one within 5 heading sigmas)."""
    text = (ROOT / "scenarios" / "sea" / "sensors.toml").read_text().replace("t = 20.0", "t = 1.0")
    f = paper_scenario(tmp_path, 2.0, name="looked", base=text.replace('name = "sensors"', 'name = "paper"'))
    fleet("run", f, "--engine", "inprocess", "--out", str(tmp_path / "runs"), "--quiet")
    d = run_dir(tmp_path / "runs")
    s = summary(d)
    assert s["sensors"]["rate_hz"] == 20.0 and s["sensors"]["ships"][0]["position_sigma"] == 0.02
    assert undocumented_report_fields(s) == []
    out = fleet("report", str(d)).stdout
    assert "sensors: noise sigma position 0.01 m, heading 0.005 rad" in out and "20 Hz, dead-reckoned" in out
    data = read_run(d / "run.mcap", quiet=True)
    sent = write_rrd(data, tmp_path / "run.rrd", quiet=True)
    for sid in (1, 2, 3):
        assert sent[f"/sensors/heading/ship{sid}"] == 201 and sent[f"/map/ship{sid}/measured"] > 0
        gd, st = data.ships[sid].guidance, data.ships[sid]
        assert np.array_equal(gd["step"], st.state_step)
        fresh = (gd["step"] % 5 == 0) & ~((sid == 1) & (gd["step"] >= 100) & (gd["step"] < 200))
        dpsi = (gd["eta_measured"][:, 2] - st.eta[:, 2])[fresh]  # a fresh sample: the noise alone
        assert 0 < np.abs(dpsi).max() < 5 * 0.005, sid


def test_the_settled_statistics_are_those_of_the_last_half_by_hand():
    """err = t on t = 0 .. 100 s: the last half is 50 .. 100, mean 75, p95 (linear interpolation
    between samples) 50 + 0.95 * 50 = 97.5; a run shorter than one sample has none."""
    from fleet.metrics import settled_stats

    t = np.linspace(0.0, 100.0, 10001)
    mean, p95 = settled_stats(t, t.copy())
    assert abs(mean - 75.0) < 1e-9 and abs(p95 - 97.5) < 1e-9
    assert settled_stats(np.zeros(0), np.zeros(0)) == (None, None)


def test_a_sensor_study_draws_every_run_at_its_noise_and_p95(tmp_path):
    """The shipped study's figure from made-up rows: one dot per run that finished, at its noise and
    its settled_p95_m, a cross per diverged run; the sweep's rows have the settled columns."""
    import xml.etree.ElementTree as ET

    from fleet.sweep import load_sweep, row_columns
    from logging_tools.sweep_figure import settled_svg, varies_sea

    sw = load_sweep(ROOT / "scenarios" / "sweeps" / "sea_noise.toml")
    assert varies_sea(sw) and {"settled_p95_m", "settled_mean_m"} <= set(row_columns(sw))
    rows = [{"run_id": r.run_id, "status": "ok", "settled_p95_m": 0.01 * (1 + r.run_id)} for r in sw.runs]
    rows[-1] = {"run_id": rows[-1]["run_id"], "status": "diverged", "settled_p95_m": None}
    root = ET.fromstring(settled_svg(sw, rows))
    dots = [e for e in root.iter("{http://www.w3.org/2000/svg}circle") if e.get("class") == "run"]
    assert len(dots) == len(rows) - 1
    for d in dots:
        r = sw.runs[int(d.get("data-run"))]
        assert float(d.get("data-y")) == 0.01 * (1 + r.run_id)
        assert float(d.get("data-x")) == r.scenario.sensors.position_sigma
    assert len([e for e in root.iter("{http://www.w3.org/2000/svg}path") if e.get("class") == "diverged"]) == 1
