"""Fault studies: sweeps that draw a fault (choices, derived fields), the figures of a fault study
(fleet.metrics.fault_study) on hand-built runs whose answers are known by construction, and the rows
of a fault sweep against the same scenarios run alone and against their recordings."""

from __future__ import annotations

import csv
import json
import math
import re
import subprocess
import sys
from pathlib import Path

import msgspec
import numpy as np
import pytest

from fleet import messages as m
from fleet.faults import KillFault, RestartFault, ThrustLimitFault
from fleet.metrics import FAULT_STUDY_FIELDS, fault_study, study_fault
from fleet.scenario_toml import parse_scenario
from fleet.sweep import SweepError, load_sweep

# Hand-built runs: a straight path heading north, so a slot eps_f = [along, cross] with the leader at
# varpi_1 is (varpi_1 + along, cross); each ship placed at its slot plus a chosen offset.
DT = 0.5
STEPS = 21  # 0..20, t = 0..10 s

BASE = """
name = "hand"
lost_command = "zero"
[path]
kind = "line"
origin = [0.0, 0.0]
heading_deg = 0.0
[leader]
speed = 0.25
varpi0 = 0.0
[gains]
k_psi = 10.0
K_nu = [[10.0, 0.0, 0.0], [0.0, 10.0, 0.0], [0.0, 0.0, 10.0]]
Gamma = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
gamma = 1.0
delta_e = 1.0
delta_omega = 1.0
sigma = 0.9
[disturbance]
magnitude = 0.0
from_deg = 0.0
[timing]
dt = 0.5
duration = 10.0
mode = "lockstep"
[[ships]]
id = 1
slot = [-2.0, -2.0]
eta0 = [-2.0, -2.0, 0.0]
[[ships]]
id = 2
slot = [0.0, 0.0]
eta0 = [0.0, 0.0, 0.0]
[[ships]]
id = 3
slot = [-2.0, 2.0]
eta0 = [-2.0, 2.0, 0.0]
[formation]
strategy = "{strategy}"
kappa = 0.8
{faults}
"""

KILL_RESTART = """
[[faults]]
kind = "restart"
ship = 3
t = 6.0
[[faults]]
kind = "kill"
ship = 3
t = 2.1
"""  # the restart first in the file: the study's fault is the earliest, the kill


def scenario(faults: str = KILL_RESTART, strategy: str = "trajectory_tracking"):
    return parse_scenario(BASE.format(strategy=strategy, faults=faults), "hand")


def placed(sc, leader: np.ndarray, offsets: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
    """Each ship at its slot (heading north: varpi_1 + along, cross) plus its offset (north, east) per step."""
    out = {}
    for s in sc.ships:
        eta = np.zeros((STEPS, 3))
        eta[:, 0] = leader + s.slot[0] + offsets[s.id][:, 0]
        eta[:, 1] = s.slot[1] + offsets[s.id][:, 1]
        out[s.id] = eta
    return out


def ev(kind: str, ship: int | None, step: int) -> m.Event:
    return m.Event(m.SCHEMA_VERSION, step * DT, kind, ship, "", step)


def kill_run():
    """Ship 3 killed at 2.1 s (lands on step 4, t = 2.0: 2.1 is nearer 2.0 than 2.5), lost at step 5,
    back at step 10; 5 m east of its slot while out (steps 5-9), 2 m at steps 4 and 10-13, in its
    slot from step 14. Ship 2 0.3 m north at step 7, ship 1 0.06 m east at step 16 (inside 0.1 m);
    ship 1 1.5 m off at step 1, before the fault."""
    sc = scenario()
    leader = 0.125 * np.arange(STEPS)  # varpi_1 (|p'| = 1): any track will do, the slots move with it
    off = {sid: np.zeros((STEPS, 2)) for sid in (1, 2, 3)}
    off[3][[4, 10, 11, 12, 13], 1] = 2.0
    off[3][5:10, 1] = 5.0
    off[2][7, 0] = 0.3
    off[1][16, 1] = 0.06
    off[1][1, 0] = 1.5
    events = [ev("run_started", None, 0), ev("fault", 3, 4), ev("member_lost", 3, 5), ev("stale", 3, 6),
              ev("member_rejoined", 3, 10), ev("member_lost", 3, 15)]  # a later loss is not the notice
    return sc, leader, placed(sc, leader, off), events


@pytest.mark.timeout(30)
def test_kill_and_restart_figures_are_the_constructed_ones():
    sc, leader, eta, events = kill_run()
    assert study_fault(sc)[0] == 1  # the earliest, not the first in the file
    got = fault_study(sc, np.arange(STEPS), eta, events, leader)
    assert set(got) == set(FAULT_STUDY_FIELDS)
    assert got["fault_t_s"] == 2.0
    assert got["notice_s"] == pytest.approx(0.5)  # lost at step 5 (2.5 s)
    assert got["whole_again_s"] == pytest.approx(7.0 - 2.0)  # ship 3 last outside at step 13
    assert got["unfaulted_max_error_m"] == pytest.approx(0.3)  # ship 2 at step 7; ship 1's 1.5 m was before
    # ship 3 counts in the shape only while a member (steps 4 and 10-13: 2 m from the others' shape)
    assert got["composition_error_max_m"] == pytest.approx(2.0)
    assert got["leader_speed_min_m_s"] == 0.25  # tracking: the leader keeps U_1


@pytest.mark.timeout(30)
def test_a_ship_still_out_at_the_end_never_makes_the_formation_whole():
    sc, leader, eta, events = kill_run()
    eta[3][-1, 1] += 0.2
    got = fault_study(sc, np.arange(STEPS), eta, events, leader)
    assert got["whole_again_s"] is None
    eta[3][:, 1] = sc.ship(3).slot[1]  # never out of its slot after all: whole at once
    eta[2][7, 0] -= 0.3
    got = fault_study(sc, np.arange(STEPS), eta, events, leader)
    assert got["whole_again_s"] == 0.0


@pytest.mark.timeout(30)
def test_a_kill_nobody_notices_has_no_notice_time():
    sc, leader, eta, events = kill_run()
    got = fault_study(sc, np.arange(STEPS), eta, [e for e in events if e.kind != "member_lost"], leader)
    assert got["notice_s"] is None
    # another ship's loss is not this fault's notice
    got = fault_study(sc, np.arange(STEPS), eta, [ev("member_lost", 1, 6)], leader)
    assert got["notice_s"] is None


@pytest.mark.timeout(30)
def test_a_fleet_wide_fault_leaves_every_ship_unfaulted_and_a_thrust_limit_names_its_ship():
    sc = scenario('[[faults]]\nkind = "disturbance"\nt = 3.0\nmagnitude = 1.0\nfrom_deg = 90.0\n')
    leader = 0.125 * np.arange(STEPS)
    off = {sid: np.zeros((STEPS, 2)) for sid in (1, 2, 3)}
    off[3][9, 0] = 0.7
    off[2][4, 1] = 0.4
    off[1][5, 0] = 0.9  # step 5 is before the fault (3.0 s lands on step 6)
    eta = placed(sc, leader, off)
    got = fault_study(sc, np.arange(STEPS), eta, [], leader)
    assert got["fault_t_s"] == 3.0 and got["notice_s"] is None
    assert got["unfaulted_max_error_m"] == pytest.approx(0.7)  # ship 3 is unfaulted too
    assert got["whole_again_s"] == pytest.approx(5.0 - 3.0)  # ship 3 out at step 9 (4.5 s)
    sc = scenario('[[faults]]\nkind = "thrust_limit"\nship = 3\nt = 3.0\nlimit = [1.0, 1.0, 1.0]\n')
    got = fault_study(sc, np.arange(STEPS), placed(sc, leader, off), [], leader)
    assert got["unfaulted_max_error_m"] == pytest.approx(0.0, abs=1e-12)  # ships 1-2 after step 6
    assert got["notice_s"] is None


@pytest.mark.timeout(30)
def test_path_following_takes_the_broadcast_leader_and_its_lowest_speed_after_the_fault():
    faults = '[[faults]]\nkind = "feedback_loss"\nship = 1\nt = 3.0\nduration = 2.0\nprobability = 1.0\n'
    sc = scenario(faults, "path_following")
    leader = 0.05 * np.arange(STEPS)  # a leader at 0.1 m/s, not U_1: the slots follow it
    U = np.full(STEPS, 0.25)
    U[2] = 0.05  # before the fault (lands on step 6): not the fault's
    U[8] = 0.12
    U[15] = 0.2
    off = {sid: np.zeros((STEPS, 2)) for sid in (1, 2, 3)}
    off[1][8:11, 0] = -0.5  # ship 1 dropped by the leader at step 8, included again at 11
    off[2][9, 1] = 0.25
    eta = placed(sc, leader, off)
    events = [ev("leader_member_dropped", 1, 8), ev("leader_member_included", 1, 11)]
    got = fault_study(sc, np.arange(STEPS), eta, events, leader, U)
    assert got["leader_speed_min_m_s"] == 0.12
    assert got["unfaulted_max_error_m"] == pytest.approx(0.25)  # against the broadcast leader
    assert got["whole_again_s"] == pytest.approx(5.5 - 3.0)  # ship 1 last out at step 10
    # under path following the members are the leader's: ship 1 leaves the shape at 8, is back at 11
    assert got["composition_error_max_m"] == pytest.approx(0.25)
    assert got["notice_s"] is None  # a link fault is no member loss
    # the same positions against the paper's leader (a wrong track) would be far from every slot
    wrong = fault_study(sc, np.arange(STEPS), eta, events, 0.125 * np.arange(STEPS), U)
    assert wrong["unfaulted_max_error_m"] > 1.0


@pytest.mark.timeout(30)
def test_a_leader_kill_is_noticed_by_the_first_vessel_that_loses_it():
    faults = '[[faults]]\nkind = "kill"\ntarget = "leader"\nt = 4.0\n'
    sc = scenario(faults, "path_following")
    leader = 0.125 * np.arange(STEPS)
    eta = placed(sc, leader, {sid: np.zeros((STEPS, 2)) for sid in (1, 2, 3)})
    # (a loss before the fault, t = 4.0 s at step 8, is not its notice; nor a member's loss)
    events = [ev("leader_lost", 2, 6), ev("leader_lost", 1, 11), ev("leader_lost", 3, 9), ev("member_lost", 3, 8)]
    got = fault_study(sc, np.arange(STEPS), eta, events, leader, np.full(STEPS, 0.25))
    assert got["fault_t_s"] == 4.0
    assert got["notice_s"] == pytest.approx(9 * DT - 4.0)
    assert got["unfaulted_max_error_m"] == 0.0 and got["whole_again_s"] == 0.0


@pytest.mark.timeout(30)
def test_a_run_without_faults_has_no_fault_figures():
    sc = scenario("")
    leader = 0.125 * np.arange(STEPS)
    eta = placed(sc, leader, {sid: np.zeros((STEPS, 2)) for sid in (1, 2, 3)})
    assert fault_study(sc, np.arange(STEPS), eta, [], leader) == dict.fromkeys(FAULT_STUDY_FIELDS)


# -- sweep files that draw faults ---------------------------------------------------------------------

ROOT = Path(__file__).resolve().parent.parent
STUDY_BASE = (ROOT / "scenarios" / "fault_study.toml").read_text()
NO_FAULTS = STUDY_BASE[: STUDY_BASE.index("[[faults]]")]

KILL_SWEEP = """
name = "{name}"
base = "base.toml"
samples = {samples}
seed = {seed}
duration = {duration}
{grid}
[[random]]
field = "faults[0].t"
low = {low}
high = {high}

[[random]]
field = "faults[0].ship"
choices = [1, 2, 3]

[[derived]]
field = "faults[1].t"
from = "faults[0].t"
offset = {offset}

[[derived]]
field = "faults[1].ship"
from = "faults[0].ship"
"""
STRATEGIES = '[[grid]]\nfield = "formation.strategy"\nvalues = ["trajectory_tracking", "path_following"]\n'
# a thrust limit (what the in-process engine runs today) for `offset` seconds, lifted by a second one
LIMIT_FAULTS = """
[[faults]]
kind = "thrust_limit"
ship = 3
t = 6.0
limit = [0.3, 0.3, 0.05]

[[faults]]
kind = "thrust_limit"
ship = 3
t = 8.0
limit = [1000.0, 1000.0, 1000.0]
"""


def study_files(d: Path, base: str, **kw: object) -> Path:
    (d / "base.toml").write_text(base)
    f = d / f"{kw['name']}.toml"
    f.write_text(KILL_SWEEP.format(**{"grid": "", "samples": 2, "seed": 5, "duration": 10.0, "low": 2.0,
                                      "high": 4.0, "offset": 3.0, **kw}))
    return f


def test_a_drawn_kill_restart_pair_moves_together(tmp_path):
    f = study_files(tmp_path, STUDY_BASE, name="pair", samples=40, duration=200.0, low=20.0, high=120.0,
                    offset=30.0, grid=STRATEGIES)
    sw = load_sweep(f)
    assert len(sw.runs) == 80 and sw.varies_faults
    assert sw.columns == ["formation.strategy", "faults[0].t", "faults[0].ship", "faults[1].t", "faults[1].ship"]
    seen = set()
    for r in sw.runs:
        kill, restart = r.scenario.faults
        assert isinstance(kill, KillFault) and isinstance(restart, RestartFault)
        assert 20.0 <= kill.t <= 120.0 and restart.t == kill.t + 30.0 and restart.ship == kill.ship
        assert r.values["faults[0].t"] == kill.t and r.values["faults[1].t"] == restart.t
        assert r.values["faults[0].ship"] == kill.ship
        seen.add(kill.ship)
        # the drawn scenario's text holds it (what the run records and `fleet run` reads back)
        assert f"t = {kill.t!r}" in r.text and f"t = {restart.t!r}" in r.text
    assert seen == {1, 2, 3}
    # common random numbers: both strategies see the same 40 draws
    assert [r.scenario.faults for r in sw.runs[:40]] == [r.scenario.faults for r in sw.runs[40:]]
    assert {r.scenario.formation.strategy for r in sw.runs[40:]} == {"path_following"}
    # without a seed change the draws stay; another seed draws others
    g = study_files(tmp_path, STUDY_BASE, name="pair", samples=40, duration=200.0, low=20.0, high=120.0,
                    offset=30.0, grid=STRATEGIES, seed=6)
    assert [r.scenario.faults for r in load_sweep(g).runs] != [r.scenario.faults for r in sw.runs]


def test_the_shipped_study_draws_what_it_says():
    sw = load_sweep(ROOT / "scenarios" / "sweeps" / "kill_restart.toml")
    assert len(sw.runs) == 200 and sw.spec.samples == 100
    assert [r.scenario.formation.strategy for r in sw.runs[::100]] == ["trajectory_tracking", "path_following"]
    for r in sw.runs:
        kill, restart = r.scenario.faults
        assert isinstance(kill, KillFault) and 20.0 <= kill.t <= 120.0
        assert isinstance(restart, RestartFault) and restart.t == kill.t + 30.0 and restart.ship == kill.ship
        # long enough for the member restarted last to come back (about 60 s, measured)
        assert r.scenario.timing.duration >= restart.t + 70.0


BAD_FAULT_SWEEPS = [
    ('[[random]]\nfield = "faults[0].ship"\nchoices = []\n', "$.random[0].choices: must hold at least one value"),
    ('[[random]]\nfield = "faults[0].ship"\nchoices = [1, 7]\n',  # run 0 draws the 7
     "run 0 (faults[0].ship = 7): $.faults[0].ship: no ship with id 7"),
    ('[[random]]\nfield = "faults[0].ship"\nchoices = [7, 1]\n[[derived]]\nfield = "faults[1].ship"\n'
     'from = "faults[0].ship"\n',  # run 0 draws the 1: the 7, never drawn, is still refused
     "$.random[0].choices[0]: 7 at faults[0].ship: $.faults[0].ship: no ship with id 7"),
    ('[[random]]\nfield = "faults[0].ship"\nchoices = [1]\nlow = 1.0\nhigh = 2.0\n',
     "$.random[0].choices: give either `choices` or `low` and `high`, not both"),
    ('[[random]]\nfield = "faults[0].t"\nlow = 1.0\n', "$.random[0].high: missing: give `low` and `high`"),
    ('[[random]]\nfield = "faults[2].t"\nlow = 1.0\nhigh = 2.0\n',
     "$.random[0].field: 'faults[2].t': faults has 2 entries, no index 2"),
    ('[[random]]\nfield = "faults[0].tt"\nlow = 1.0\nhigh = 2.0\n', "$.random[0].field: 'faults[0].tt': no field `tt`"),
    ('[[derived]]\nfield = "faults[1].t"\nfrom = "faults[0].when"\noffset = 1.0\n',
     "$.derived[0].from: 'faults[0].when': no field `when`"),
    ('[[derived]]\nfield = "faults[1].t"\nfrom = "faults[*].t"\n', "$.derived[0].from: 'faults[*].t' names 2 places"),
    ('[[derived]]\nfield = "faults[1].t"\nfrom = "faults[1].t"\n',
     "$.derived[0].from: 'faults[1].t' is the field it sets"),
    ('[[derived]]\nfield = "faults[1].t"\nfrom = "faults[0].kind"\noffset = 1.0\n',
     "$.derived[0].offset: 'faults[0].kind' is 'kill' in run 0, not a number to offset"),
    ('[[derived]]\nfield = "faults[1].t"\nfrom = "faults[0].t"\noffset = nan\n', "$.derived[0].offset: must be finite"),
    ('[[derived]]\nfield = "faults[1].t"\nfrom = "faults[0].t"\n[[derived]]\nfield = "faults[1].t"\n'
     'from = "faults[0].t"\noffset = 1.0\n', "a field is varied twice: faults[1].t"),
    ('[[random]]\nfield = "faults[0].t"\nlow = 1.0\nhigh = 2.0\n[[derived]]\nfield = "faults[0].t"\n'
     'from = "faults[1].t"\n', "a field is varied twice: faults[0].t"),
    ('[[derived]]\nfield = "faults[1].t"\nfrom = "faults[0].t"\noffset = -1.0\n',
     "(faults[1].t = 4.0): $.faults[1]: restart of ship 3 without an earlier kill"),
    ('[[derived]]\nfield = "faults[1].t"\nfrom = "faults[0].t"\noffset = 500.0\n',
     "$.faults[1].t: must be within the run [0, 10.0), got 505.0"),
    ('[[grid]]\nfield = "faults[0].kind"\nvalues = ["freeze"]\n', "missing required field `duration`"),
    ('[[derived]]\nfield = "faults[1].ship"\nfrom = "faults[0].ship"\noffset = 1.0\n',
     "(faults[1].ship = 4.0): Expected `int | null`, got `float` - at `$.faults[1].ship`"),
]


@pytest.mark.parametrize("extra,message", BAD_FAULT_SWEEPS)
def test_a_bad_fault_axis_gets_its_specific_error(tmp_path, extra, message):
    base = NO_FAULTS + '[[faults]]\nkind = "kill"\nship = 3\nt = 5.0\n[[faults]]\nkind = "restart"\nship = 3\nt = 7.0\n'
    (tmp_path / "base.toml").write_text(base)
    f = tmp_path / "bad.toml"
    f.write_text(f'name = "bad"\nbase = "base.toml"\nduration = 10.0\n{extra}')
    with pytest.raises(SweepError) as e:
        load_sweep(f)
    assert message in str(e.value) and str(e.value).startswith(str(f)), str(e.value)
    assert "\n" not in str(e.value)


# -- rows of a sweep on Dask, against the same scenarios run alone and against their recordings -------

def fleet(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "launch.cli", *args], capture_output=True, text=True, cwd=ROOT,
                          timeout=timeout)


def rows_of(path: Path) -> dict[int, dict[str, str]]:
    with open(path, newline="") as f:
        return {int(r["run_id"]): r for r in csv.DictReader(f)}


def line_errors(sc, eta: dict[int, np.ndarray], varpi_1: np.ndarray) -> dict[int, np.ndarray]:
    """|R(chi)^T (p - p_1) - eps_f| written out for a straight line from the origin (|p'| = 1):
    p_1 = varpi_1 (cos chi, sin chi), independent of fleet.metrics."""
    chi = math.radians(sc.path.heading_deg)
    c, s = math.cos(chi), math.sin(chi)
    out = {}
    for sh in sc.ships:
        dx, dy = eta[sh.id][:, 0] - c * varpi_1, eta[sh.id][:, 1] - s * varpi_1
        out[sh.id] = np.hypot(c * dx + s * dy - sh.slot[0], -s * dx + c * dy - sh.slot[1])
    return out


def recorded_leader(sc, data, n: int) -> np.ndarray:
    """varpi_1 by step: the recorded broadcasts under path following, U_1 t under tracking (a line)."""
    if not sc.path_following:
        return sc.leader.speed * sc.timing.dt * np.arange(n)
    by_step = {x.step: x.varpi_1 for x in data.leader}
    assert sorted(by_step) == list(range(n))  # a broadcast at every step (no leader fault here)
    return np.array([by_step[k] for k in range(n)])


def format_row_all(row: dict) -> dict[str, str]:
    from launch.sweep import format_row

    return format_row(list(row), row)


def study_columns_equal(row: dict[str, str], recomputed: dict) -> None:
    from fleet.metrics import FAULT_STUDY_FIELDS
    from fleet.sweep import SHIP_FIELDS
    from launch.sweep import format_row

    cols = ["status", "settle_s", *FAULT_STUDY_FIELDS,
            *(f"ship{sid}_{f}" for sid in (1, 2, 3) for f in SHIP_FIELDS)]
    assert format_row(cols, recomputed) == {c: row[c] for c in cols}


@pytest.fixture(scope="module")
def limit_sweep(tmp_path_factory):
    """A fault study the in-process engine runs today: ship drawn, a thrust limit at a drawn time,
    lifted 3 s later, under both strategies; every run recorded."""
    d = tmp_path_factory.mktemp("limit")
    f = study_files(d, NO_FAULTS + LIMIT_FAULTS, name="limit", grid=STRATEGIES)
    p = fleet("sweep", str(f), "--workers", "2", "--out", str(d / "runs"), "--record", "all")
    return d, f, p


@pytest.mark.timeout(400)
def test_a_drawn_fault_row_equals_the_scenario_run_alone_and_its_recording(limit_sweep):
    from logging_tools.mcap_io import read_run
    from logging_tools.report import recorded_row

    d, f, p = limit_sweep
    assert p.returncode == 0, p.stdout + p.stderr
    assert "fault study (median / worst over the runs):" in p.stdout
    sweep = load_sweep(f)
    rows = rows_of(d / "runs" / "limit" / "results.csv")
    assert sorted(rows) == [0, 1, 2, 3]
    for i, r in rows.items():
        sc = sweep.runs[i].scenario
        limit, lift = sc.faults
        assert isinstance(limit, ThrustLimitFault) and lift.t == limit.t + 3.0 and lift.ship == limit.ship
        assert float(r["faults[0].t"]) == limit.t and int(r["faults[0].ship"]) == limit.ship
        # the row recomputed from the run's own recording
        data = read_run(d / "runs" / "limit" / "runs" / str(i) / "run.mcap")
        assert data.scenario == sc
        study_columns_equal(r, recorded_row(data))
        # the figures, against the formation error written out here
        k0 = round(limit.t / sc.timing.dt)
        assert float(r["fault_t_s"]) == pytest.approx(k0 * sc.timing.dt, abs=1e-12)
        assert r["notice_s"] == ""  # a thrust limit is noticed by nobody
        n = sc.steps + 1
        eta = {sid: data.ships[sid].eta for sid in sc.ship_ids}
        err = line_errors(sc, eta, recorded_leader(sc, data, n))
        others = [sid for sid in sc.ship_ids if sid != limit.ship]
        want = max(float(err[sid][k0:].max()) for sid in others)
        assert float(r["unfaulted_max_error_m"]) == pytest.approx(want, rel=1e-9, abs=1e-12)
        speed = 0.25 if not sc.path_following else min(x.U for x in data.leader if x.step >= k0)
        assert float(r["leader_speed_min_m_s"]) == speed
        if sc.path_following:
            assert speed < 0.25  # the leader slowed for the limited member
    # the same drawn scenario alone, distributed (real processes, Zenoh) and in-process: the same row
    for i in (0, 2):  # one per strategy
        scen = d / f"drawn-{i}.toml"
        scen.write_text(sweep.runs[i].text)
        for engine in ("distributed", "inprocess"):
            single = fleet("run", str(scen), "--engine", engine, "--quiet", "--out", str(d / "single"),
                           "--run-name", f"{engine}-{i}")
            assert single.returncode == 0, single.stdout + single.stderr
            study_columns_equal(rows[i], recorded_row(read_run(d / "single" / f"{engine}-{i}" / "run.mcap")))


@pytest.mark.timeout(120)
def test_the_study_figure_and_summary_are_computed_from_the_rows(limit_sweep):
    import xml.etree.ElementTree as ET

    from fleet.metrics import FAULT_STUDY_FIELDS

    d, f, p = limit_sweep
    assert p.returncode == 0, p.stdout + p.stderr
    rows = rows_of(d / "runs" / "limit" / "results.csv")
    series = {0: [0, 1], 1: [2, 3]}  # grid point -> run ids (2 samples each)
    summary = json.loads((d / "runs" / "limit" / "summary.json").read_text())
    study = summary["fault_study"]
    assert [e["formation.strategy"] for e in study] == ["trajectory_tracking", "path_following"]
    for g, ids in series.items():
        for col in FAULT_STUDY_FIELDS:
            vals = [float(rows[i][col]) for i in ids if rows[i][col] != ""]
            got = study[g][col]
            assert got["none"] == len(ids) - len(vals)
            if vals:
                assert got["p50"] == pytest.approx(float(np.median(vals)))
                assert (got["min"], got["max"]) == (min(vals), max(vals))
    root = ET.parse(d / "runs" / "limit" / "sweep.svg").getroot()
    ns = "{http://www.w3.org/2000/svg}"
    panels = {g.get("data-column"): g for g in root.iter(f"{ns}g") if g.get("data-column")}
    assert set(panels) == {"whole_again_s", "unfaulted_max_error_m", "composition_error_max_m",
                           "leader_speed_min_m_s"}
    for col, panel in panels.items():
        x0, x1 = float(panel.get("data-x0")), float(panel.get("data-x1"))
        y0, y1 = float(panel.get("data-y0")), float(panel.get("data-y1"))
        bx, by, bw, bh = (float(panel.get(k)) for k in ("data-x", "data-y", "data-w", "data-h"))
        drawn = {int(c.get("data-run")): c for c in panel.iter(f"{ns}circle") if c.get("class") == "run"}
        assert sorted(drawn) == sorted(i for i in rows if rows[i][col] != "")
        for i, c in drawn.items():
            x, y = float(rows[i]["fault_t_s"]), float(rows[i][col])
            assert (float(c.get("data-x")), float(c.get("data-y"))) == (x, y)
            # where it is drawn: the panel's own scale
            assert float(c.get("cx")) == pytest.approx(bx + (x - x0) / (x1 - x0) * bw, abs=0.01)
            assert float(c.get("cy")) == pytest.approx(by + bh - (y - y0) / (y1 - y0) * bh, abs=0.01)
        medians = {int(m.get("data-series")): float(m.get("data-y")) for m in panel.iter(f"{ns}line")
                   if m.get("class") == "median"}
        for g, ids in series.items():
            vals = [float(rows[i][col]) for i in ids if rows[i][col] != ""]
            assert (g in medians) == bool(vals)
            if vals:
                assert medians[g] == pytest.approx(float(np.median(vals)))
        # each median's label inside its panel, on no run's dot, no line and no other label
        from logging_tools.figure import crosses, inside, overlaps, text_box

        boxes = [text_box(float(t.get("x")), float(t.get("y")), float(t.get("font-size")), "".join(t.itertext()),
                          t.get("text-anchor")) for t in panel.iter(f"{ns}text") if t.get("class") == "median-label"]
        assert len(boxes) == len(medians)
        dots = [(float(c.get("cx")) - 3, float(c.get("cy")) - 3, float(c.get("cx")) + 3, float(c.get("cy")) + 3)
                for c in drawn.values()]
        segs = np.array([[float(m.get(k)) for k in ("x1", "y1", "x2", "y2")] for m in panel.iter(f"{ns}line")
                         if m.get("class") == "median"]).reshape(-1, 4)
        for j, b in enumerate(boxes):
            assert inside(b, (bx, by, bw, bh)) and not crosses(b, segs), (col, b)
            assert not any(overlaps(b, o) for o in dots + boxes[:j] + boxes[j + 1:]), (col, b)
    title = "".join(root.find(f"{ns}text").itertext())
    assert re.search(r"fault study limit: 4 of 4 runs", title), title


@pytest.mark.timeout(300)
def test_a_drawn_kill_row_from_a_distributed_run_holds_what_the_states_and_events_say(tmp_path):
    """A drawn kill and restart, run alone by the distributed engine (real processes; a sweep's
    in-process runs take kills once the engine applies them at the machine level): its row,
    recomputed from the recording, against the formation written out here, the events, and the
    other members' run without the fault (tracking is decentralized: they move as if alone)."""
    from launch.inprocess import fault_free_eta
    from logging_tools.mcap_io import read_run
    from logging_tools.report import recorded_row

    f = study_files(tmp_path, STUDY_BASE, name="kill", samples=1, seed=2, duration=12.0, low=3.0, high=5.0,
                    offset=3.0)
    run = load_sweep(f).runs[0]
    sc = run.scenario
    kill, restart = sc.faults
    scen = tmp_path / "drawn.toml"
    scen.write_text(run.text)
    p = fleet("run", str(scen), "--quiet", "--out", str(tmp_path / "runs"), "--run-name", "kill")
    assert p.returncode == 0, p.stdout + p.stderr
    data = read_run(tmp_path / "runs" / "kill" / "run.mcap")
    row = recorded_row(data)
    dt = sc.timing.dt
    k0 = round(kill.t / dt)
    assert row["fault_t_s"] == pytest.approx(k0 * dt, abs=1e-12)
    lost = [e for e in data.events if e.kind == "member_lost" and e.ship == kill.ship]
    back = [e for e in data.events if e.kind == "member_rejoined" and e.ship == kill.ship]
    assert len(lost) == 1 and len(back) == 1 and lost[0].step >= k0
    assert row["notice_s"] == pytest.approx(lost[0].step * dt - k0 * dt, abs=1e-9)
    n = sc.steps + 1
    eta = {sid: data.ships[sid].eta for sid in sc.ship_ids}
    assert all(len(e) == n for e in eta.values())  # the plant publishes a dead member's state too
    err = line_errors(sc, eta, sc.leader.speed * dt * np.arange(n))
    others = [sid for sid in sc.ship_ids if sid != kill.ship]
    assert row["unfaulted_max_error_m"] == pytest.approx(max(float(err[s][k0:].max()) for s in others), rel=1e-9)
    # the others moved exactly as they do without the kill
    alone = msgspec.structs.replace(sc, ships=[sc.ship(s) for s in others], faults=[])
    ref = fault_free_eta(alone, sc.steps)
    for j, sid in enumerate(others):
        assert np.abs(eta[sid] - ref[:, j]).max() == 0.0
    # the killed member drifts out of its slot (no thrust, 1 N from the north) and is not back by the end
    assert err[kill.ship][k0:].max() > 0.1 and row["whole_again_s"] is None
    # the shape of the members: the killed one out of it from its loss to its rejoin
    member = np.ones(n, bool)
    member[lost[0].step:back[0].step] = False
    pairs = []
    chi = math.radians(sc.path.heading_deg)
    R = np.array([[math.cos(chi), -math.sin(chi)], [math.sin(chi), math.cos(chi)]])
    for a in sc.ship_ids:
        for b in sc.ship_ids:
            if a < b:
                d = eta[a][:, :2] - eta[b][:, :2] - R @ (np.subtract(sc.ship(a).slot, sc.ship(b).slot))
                e = np.hypot(d[:, 0], d[:, 1])
                if kill.ship in (a, b):
                    e = np.where(member, e, 0.0)
                pairs.append(e[k0:])
    assert row["composition_error_max_m"] == pytest.approx(float(np.max(pairs)), rel=1e-9)
    assert row["leader_speed_min_m_s"] == 0.25
    # the sweep's own task, the in-process engine, gives the same row (once it runs kills: until
    # then `fleet sweep` refuses them, tested in test_sweep.py)
    from launch.inprocess import unsupported_faults
    from launch.sweep import run_one

    if not unsupported_faults(sc):
        study_columns_equal({k: v for k, v in format_row_all(run_one(0, run.text, "none", None)).items()}, row)


@pytest.mark.timeout(180)
def test_runs_go_sample_by_sample_across_the_grid(tmp_path):
    """One worker takes the runs in the order they are submitted: each sample at every grid point
    before the next sample, so that a sweep stopped early holds comparable grid points."""
    f = study_files(tmp_path, NO_FAULTS + LIMIT_FAULTS, name="order", grid=STRATEGIES, samples=3, duration=1.0,
                    low=0.2, high=0.4, offset=0.3)
    p = fleet("sweep", str(f), "--workers", "1", "--out", str(tmp_path / "runs"))
    assert p.returncode == 0, p.stdout + p.stderr
    with open(tmp_path / "runs" / "order" / "results.csv", newline="") as fh:
        order = [int(r["run_id"]) for r in csv.DictReader(fh)]
    assert order == [0, 3, 1, 4, 2, 5]  # run id = grid point * samples + sample
