"""`fleet sweep` on a real Dask cluster: the embedded local one, and an external scheduler with two
workers started here as processes on loopback. Rows are checked against single `fleet run`s of
the same drawn scenarios, across clusters, after a worker is killed and after an interrupt."""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from fleet.sweep import SweepError, load_sweep, non_default_fields
from launch import exitcodes

ROOT = Path(__file__).resolve().parent.parent
PAPER = (ROOT / "scenarios" / "paper.toml").read_text()
BIN = Path(sys.executable).parent

SMALL = """
name = "{name}"
base = "base.toml"
samples = 2
seed = {seed}
duration = 5.0

[[grid]]                 # 1e6 passes every rule and still blows the sampled loop up: a diverged run
field = "gains.k_psi"
values = [10.0, 1e6]

[[random]]
field = "ships[*].eta0"
low = [-20.0, -20.0, -3.14159]
high = [20.0, 20.0, 3.14159]

[[random]]
field = "disturbance.from_deg"
low = 0.0
high = 360.0
"""

LONGER = """
name = "{name}"
base = "base.toml"
samples = {samples}
seed = 5
duration = {duration}

[[random]]
field = "disturbance.from_deg"
low = 0.0
high = 360.0
"""


def write_sweep(d: Path, template: str, **kw: object) -> Path:
    (d / "base.toml").write_text(PAPER)
    f = d / f"{kw['name']}.toml"
    f.write_text(template.format(**kw))
    return f


def fleet(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "launch.cli", *args], capture_output=True, text=True, cwd=ROOT,
                          timeout=timeout)


def rows_of(out: Path, name: str) -> list[dict[str, str]]:
    with open(out / name / "results.csv", newline="") as f:
        return list(csv.DictReader(f))


def without_wall(rows: list[dict[str, str]]) -> dict[int, dict[str, str]]:
    return {int(r["run_id"]): {k: v for k, v in r.items() if k != "wall_s"} for r in rows}


def assert_each_run_once(rows: list[dict[str, str]], n: int) -> None:
    ids = [int(r["run_id"]) for r in rows]
    assert sorted(ids) == list(range(n)), ids


@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory):
    d = tmp_path_factory.mktemp("local")
    f = write_sweep(d, SMALL, name="small", seed=11)
    p = fleet("sweep", str(f), "--workers", "2", "--out", str(d / "runs"), "--record", "failures")
    return d, f, p


@pytest.mark.timeout(120)
def test_local_cluster_rows_equal_single_runs(local_sweep):
    d, f, p = local_sweep
    assert p.returncode == 0, p.stdout + p.stderr
    rows = rows_of(d / "runs", "small")
    assert_each_run_once(rows, 4)
    sweep = load_sweep(f)
    status = {int(r["run_id"]): r["status"] for r in rows}
    assert [status[i] for i in range(4)] == ["not_settled", "not_settled", "diverged", "diverged"]
    assert "picture: " in p.stdout and (d / "runs" / "small" / "sweep.svg").stat().st_size > 1000
    summary = json.loads((d / "runs" / "small" / "summary.json").read_text())
    assert summary["counts"] == {"ok": 0, "not_settled": 2, "diverged": 2, "failed": 0}
    assert not summary["interrupted"] and summary["missing"] == 0
    for r in rows:
        i = int(r["run_id"])
        run = sweep.runs[i]
        # the drawn values in the row are the ones the run's scenario holds
        assert float(r["gains.k_psi"]) == run.scenario.gains.k_psi
        assert float(r["disturbance.from_deg"]) == run.scenario.disturbance.from_deg
        assert [float(r[f"ships[1].eta0[{j}]"]) for j in range(3)] == list(run.scenario.ships[1].eta0)
        scen = d / f"drawn-{i}.toml"
        scen.write_text(run.text)
        single = fleet("run", str(scen), "--engine", "inprocess", "--quiet", "--out", str(d / "single"),
                       "--run-name", f"single-{i}")
        if r["status"] == "diverged":
            assert single.returncode == exitcodes.DIVERGED, single.stderr
            continue
        assert single.returncode == 0, single.stderr
        ships = json.loads((d / "single" / f"single-{i}" / "summary.json").read_text())["ships"]
        for s in ships:
            sid = s["ship"]
            assert (r[f"ship{sid}_settle_s"] or None) == (None if s["time_to_slot_s"] is None
                                                           else repr(s["time_to_slot_s"]))
            assert float(r[f"ship{sid}_final_error_m"]) == s["final_formation_error_m"]
            assert float(r[f"ship{sid}_max_error_m"]) == s["max_formation_error_m"]
            assert [float(r[f"ship{sid}_max_tau_{a}"]) for a in "XYN"] == [s["max_abs_tau"][a] for a in "XYN"]
    # --record failures: every run that is not ok has its MCAP, and fleet replay opens it
    for i in range(4):
        assert (d / "runs" / "small" / "runs" / str(i) / "run.mcap").exists()
    rp = fleet("replay", str(d / "runs" / "small" / "runs" / "0" / "run.mcap"), "-o", str(d / "r0.rrd"))
    assert rp.returncode == 0 and (d / "r0.rrd").stat().st_size > 0, rp.stderr
    # the same sweep again over an earlier sweep's folder: refused, the folder untouched
    before = (d / "runs" / "small" / "results.csv").read_bytes()
    again = fleet("sweep", str(f), "--workers", "1", "--out", str(d / "runs"))
    assert again.returncode == exitcodes.OUTPUT_FAILED
    assert again.stderr.count("\n") == 1 and "already exists" in again.stderr and "--resume" in again.stderr
    assert (d / "runs" / "small" / "results.csv").read_bytes() == before


def paper_formation_error(eta: np.ndarray, slot: tuple[float, float], steps: int, dt: float) -> np.ndarray:
    """|R(chi_1)^T (p - p_1) - eps_f| written out for the paper's path (x = 10 sin(0.1 w), y = w),
    the leader by its own RK4 of w' = U_1 / |p'(w)|, eq. (5): independent of fleet.metrics."""
    def rate(w: float) -> float:
        return 0.25 / math.hypot(math.cos(0.1 * w), 1.0)

    w = np.empty(steps)
    x = 0.0
    for k in range(steps):
        w[k] = x
        k1 = rate(x)
        k2 = rate(x + 0.5 * dt * k1)
        k3 = rate(x + 0.5 * dt * k2)
        k4 = rate(x + dt * k3)
        x += dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    chi = np.arctan2(1.0, np.cos(0.1 * w))
    dx, dy = eta[:, 0] - 10.0 * np.sin(0.1 * w), eta[:, 1] - w
    along = np.cos(chi) * dx + np.sin(chi) * dy
    cross = -np.sin(chi) * dx + np.cos(chi) * dy
    return np.hypot(along - slot[0], cross - slot[1])


@pytest.mark.timeout(60)
def test_recorded_runs_hold_what_their_rows_say(local_sweep):
    """The MCAP of each run that is not ok, read back: its states give the row's formation errors
    (computed here from the path's formula), its commands the row's largest thrust."""
    from logging_tools.mcap_io import read_run

    d, f, _ = local_sweep
    rows = {int(r["run_id"]): r for r in rows_of(d / "runs", "small")}
    sweep = load_sweep(f)
    for i in (0, 1):
        sc = sweep.runs[i].scenario
        data = read_run(d / "runs" / "small" / "runs" / str(i) / "run.mcap")
        assert data.scenario == sc
        for s in sc.ships:
            series = data.ships[s.id]
            assert len(series.state_step) == sc.steps + 1
            err = paper_formation_error(series.eta, s.slot, sc.steps + 1, sc.timing.dt)
            assert float(rows[i][f"ship{s.id}_final_error_m"]) == pytest.approx(err[-1], rel=1e-9, abs=1e-12)
            assert float(rows[i][f"ship{s.id}_max_error_m"]) == pytest.approx(err.max(), rel=1e-9, abs=1e-12)
            assert err[-1] > 0.1  # not settled after 5 s from a start up to 20 m away
            tau = np.abs(series.tau).max(axis=0)  # no thrust limit: what was commanded is what it got
            assert [float(rows[i][f"ship{s.id}_max_tau_{a}"]) for a in "XYN"] == list(tau)
    # a diverged run's MCAP holds every step up to the divergence, and no non-finite number
    data = read_run(d / "runs" / "small" / "runs" / "2" / "run.mcap")
    s1 = data.ships[sweep.runs[2].scenario.ship_ids[0]]
    assert 0 < len(s1.state_step) < sweep.runs[2].scenario.steps + 1 and np.isfinite(s1.eta).all()


@pytest.fixture(scope="module")
def external_cluster():
    from launch.zsession import free_port

    port = free_port()
    addr = f"tcp://127.0.0.1:{port}"
    procs = [subprocess.Popen([str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True)]
    try:
        for _ in range(2):
            procs.append(subprocess.Popen([str(BIN / "dask"), "worker", addr, "--nthreads", "1", "--no-dashboard",
                                           "--host", "127.0.0.1"], stdout=subprocess.DEVNULL,
                                          stderr=subprocess.DEVNULL, start_new_session=True, cwd=ROOT))
        from distributed import Client

        with Client(addr, timeout=60) as c:
            c.wait_for_workers(2, timeout=60)
        yield addr, procs
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()


@pytest.mark.timeout(120)
def test_external_scheduler_gives_the_same_rows_for_the_same_seed(local_sweep, external_cluster, tmp_path):
    d, f, _ = local_sweep
    addr, _ = external_cluster
    p = fleet("sweep", str(f), "--scheduler", addr, "--out", str(tmp_path / "ext"))
    assert p.returncode == 0, p.stdout + p.stderr
    ext = rows_of(tmp_path / "ext", "small")
    assert_each_run_once(ext, 4)
    assert without_wall(ext) == without_wall(rows_of(d / "runs", "small"))
    # another seed draws other scenarios (so the equality above says something)
    g = write_sweep(tmp_path, SMALL, name="small", seed=12)
    assert [r.text for r in load_sweep(g).runs] != [r.text for r in load_sweep(f).runs]


@pytest.mark.timeout(120)
def test_a_worker_killed_mid_sweep_loses_no_row_and_doubles_none(external_cluster, tmp_path):
    addr, procs = external_cluster
    n = 8
    f = write_sweep(tmp_path, LONGER, name="kill", samples=n, duration=30.0)
    out = tmp_path / "runs"
    sweep = subprocess.Popen([sys.executable, "-m", "launch.cli", "sweep", str(f), "--scheduler", addr,
                              "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             cwd=ROOT)
    csv_path = out / "kill" / "results.csv"
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline and sweep.poll() is None:
        if csv_path.exists() and len(csv_path.read_text().splitlines()) >= 2:  # header and a first row
            break
        time.sleep(0.05)
    assert sweep.poll() is None, "the sweep ended before a worker could be killed"
    os.killpg(procs[1].pid, signal.SIGKILL)  # one worker (nanny and worker process) gone mid-run
    procs[1].wait()
    so, se = sweep.communicate(timeout=100)
    assert sweep.returncode == 0, so + se
    rows = rows_of(out, "kill")
    assert_each_run_once(rows, n)
    assert {r["status"] for r in rows} <= {"ok", "not_settled"}
    # every row as the same run gives in this process (the engine is deterministic)
    from launch.sweep import run_one

    sw = load_sweep(f)
    for r in rows[:2]:
        mine = run_one(int(r["run_id"]), sw.runs[int(r["run_id"])].text, "none", None)
        assert float(r["ship1_final_error_m"]) == mine["ship1_final_error_m"]


@pytest.mark.timeout(150)
def test_interrupt_keeps_every_finished_row_and_resume_runs_only_the_rest(tmp_path):
    n = 8
    f = write_sweep(tmp_path, LONGER, name="intr", samples=n, duration=30.0)
    out = tmp_path / "runs"
    args = [sys.executable, "-m", "launch.cli", "sweep", str(f), "--workers", "2", "--out", str(out)]
    # started with SIGINT ignored, as a job a non-interactive shell puts in the background is (CI's,
    # say): the sweep still stops on it
    sweep = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                             preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    csv_path = out / "intr" / "results.csv"
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline and sweep.poll() is None:
        if csv_path.exists() and len(csv_path.read_text().splitlines()) >= 3:
            break
        time.sleep(0.05)
    assert sweep.poll() is None, "the sweep ended before it could be interrupted"
    sweep.send_signal(signal.SIGINT)
    so, se = sweep.communicate(timeout=60)
    assert sweep.returncode == exitcodes.INTERRUPTED, so + se
    assert "--resume" in se and "Traceback" not in se
    kept = rows_of(out, "intr")
    summary = json.loads((out / "intr" / "summary.json").read_text())
    assert summary["interrupted"] and summary["done"] == len(kept) and 2 <= len(kept) < n
    before = csv_path.read_bytes()
    p = fleet("sweep", str(f), "--workers", "2", "--out", str(out), "--resume")
    assert p.returncode == 0, p.stdout + p.stderr
    assert f"({len(kept)} done before, {n - len(kept)} to run)" in p.stdout
    assert csv_path.read_bytes().startswith(before)  # the earlier rows kept as they were
    rows = rows_of(out, "intr")
    assert_each_run_once(rows, n)
    summary = json.loads((out / "intr" / "summary.json").read_text())
    assert not summary["interrupted"] and summary["done"] == n and summary["missing"] == 0
    # a resume of a folder that holds another study is refused
    g = write_sweep(tmp_path, LONGER, name="intr", samples=n, duration=20.0)
    other = fleet("sweep", str(g), "--workers", "1", "--out", str(out), "--resume")
    assert other.returncode == exitcodes.BAD_INPUT and "holds another study" in other.stderr


BAD = [
    ("sample = 3\n", "unknown field `sample`"),
    ("[[random]]\nfield = \"gains.gama\"\nlow = 1.0\nhigh = 2.0\n", "no field `gama` in gains (fields:"),
    ("[[random]]\nfield = \"ships[5].eta0\"\nlow = [0.0, 0.0, 0.0]\nhigh = [1.0, 1.0, 1.0]\n",
     "ships has 3 entries, no index 5"),
    ("[[random]]\nfield = \"ships[x].eta0\"\nlow = 1.0\nhigh = 2.0\n", "bad field path 'ships[x].eta0'"),
    ("[[random]]\nfield = \"ships[*].eta0\"\nlow = [0.0, 0.0]\nhigh = [1.0, 1.0]\n",
     "$.random[0].low: 'ships[*].eta0' is a list of 3 numbers; low and high must match it"),
    ("[[random]]\nfield = \"gains.gamma\"\nlow = 50.0\nhigh = [60.0]\n",
     "$.random[0].high: must have the shape of low"),
    ("[[random]]\nfield = \"gains.gamma\"\nlow = 50.0\nhigh = 40.0\n", "$.random[0].low: must be <= high"),
    ("[[random]]\nfield = \"gains.gamma\"\nlow = 50.0\nhigh = inf\n", "low and high must be finite"),
    ("[[grid]]\nfield = \"gains.sigma\"\nvalues = [0.5, 1.5]\n",
     "run 1 (gains.sigma = 1.5): $.gains.sigma: must be in (0, 1], got 1.5"),
    ("[[grid]]\nfield = \"gains.gamma\"\nvalues = [\"fast\"]\n", "Expected `float`, got `str` - at `$.gains.gamma`"),
    ("[[grid]]\nfield = \"gains.gamma\"\nvalues = []\n", "$.grid[0].values: must hold at least one value"),
    ("[[grid]]\nfield = \"gains.gamma\"\nvalues = [1.0]\n[[grid]]\nfield = \"gains.gamma\"\nvalues = [2.0]\n",
     "$.grid[1]: the column 'gains.gamma' is already another grid axis"),
    ("[[grid]]\nfield = \"ships[*].thrust_limit\"\nvalues = [[1.0, 0.0, 1.0]]\n",
     "$.ships[0].thrust_limit: every axis limit must be > 0"),
    ("[[grid]]\nfield = \"gains.K_nu[0][1]\"\nvalues = [1.0]\n", "$.gains.K_nu: must be symmetric"),
]


@pytest.mark.parametrize("extra,message", BAD)
def test_bad_sweep_file_gets_its_specific_error(tmp_path, extra, message):
    (tmp_path / "base.toml").write_text(PAPER)
    f = tmp_path / "bad.toml"
    f.write_text(f'name = "bad"\nbase = "base.toml"\nduration = 5.0\n{extra}')
    with pytest.raises(SweepError) as e:
        load_sweep(f)
    assert message in str(e.value) and str(e.value).startswith(str(f)), str(e.value)
    assert "\n" not in str(e.value)


HEADS = [
    ('name = "a/b"\nbase = "base.toml"\n', "$.name: may hold only letters, digits"),
    ('name = "a"\nbase = "base.toml"\nsamples = 3\n', "$.samples: 3 samples with no [[random]] axis"),
    ('name = "a"\nbase = "base.toml"\nsamples = 0\n', "$.samples: must be >= 1, got 0"),
    ('name = "a"\nbase = "nope.toml"\n', "$.base: "),
    ('name = "a"\nbase = "base.toml"\nduration = 5.005\n', "$.timing.duration: must be a whole multiple"),
    ('name = "a"\nbase = "base.toml"\nduration = -1.0\n', "$.timing.duration: must be > 0"),
    ('name = "a"\nbase = \n', "TOML syntax error"),
    ('base = "base.toml"\n', "missing required field `name`"),
]


@pytest.mark.parametrize("text,message", HEADS)
def test_bad_sweep_header_gets_its_specific_error(tmp_path, text, message):
    (tmp_path / "base.toml").write_text(PAPER)
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(SweepError) as e:
        load_sweep(f)
    assert message in str(e.value), str(e.value)
    assert "\n" not in str(e.value)


@pytest.mark.timeout(60)
def test_bad_sweep_on_the_command_line_is_one_line_and_starts_nothing(tmp_path):
    (tmp_path / "base.toml").write_text(PAPER.replace('mode = "lockstep"', 'mode = "realtime"'))
    f = tmp_path / "procs.toml"
    f.write_text('name = "procs"\nbase = "base.toml"\nduration = 5.0\n')
    out = tmp_path / "runs"
    p = fleet("sweep", str(f), "--out", str(out))
    assert p.returncode == exitcodes.BAD_INPUT
    assert p.stderr.count("\n") == 1 and "$.timing.mode: a sweep runs lockstep only" in p.stderr
    assert not out.exists()
    f.write_text('name = "procs"\nbase = "base.toml"\n[[grid]]\nfield = "gains.sigma"\nvalues = [2.0]\n')
    p = fleet("sweep", str(f), "--out", str(out))
    assert p.returncode == exitcodes.BAD_INPUT and "$.gains.sigma: must be in (0, 1]" in p.stderr
    assert p.stderr.count("\n") == 1 and not out.exists()


def test_draws_depend_on_the_seed_and_the_sample_alone(tmp_path):
    """Sample s draws the same scenario whatever the number of samples or the grid point."""
    (tmp_path / "base.toml").write_text(PAPER)
    f = tmp_path / "a.toml"
    f.write_text(SMALL.format(name="a", seed=4))
    g = tmp_path / "b.toml"
    g.write_text(SMALL.format(name="a", seed=4).replace("samples = 2", "samples = 3"))
    a, b = load_sweep(f), load_sweep(g)
    eta = [r.scenario.ships[0].eta0 for r in a.runs]
    assert eta[0] == eta[2] and eta[1] == eta[3] and eta[0] != eta[1]  # both grid points, same draws
    assert [r.scenario.ships[0].eta0 for r in b.runs][:2] == eta[:2]
    for r in a.runs:  # every drawn start within its bounds
        for s in r.scenario.ships:
            assert all(lo <= x <= hi for x, lo, hi in zip(s.eta0, (-20, -20, -3.14159), (20, 20, 3.14159),
                                                          strict=True))


@pytest.mark.timeout(60)
def test_a_scheduler_out_of_reach_is_one_line_and_leaves_no_folder(tmp_path):
    from launch.zsession import free_port

    f = write_sweep(tmp_path, SMALL, name="small", seed=1)
    out = tmp_path / "runs"
    p = fleet("sweep", str(f), "--scheduler", f"tcp://127.0.0.1:{free_port()}", "--connect-timeout", "2",
              "--out", str(out))
    assert p.returncode == exitcodes.NETWORK, p.stdout + p.stderr
    assert p.stderr.count("\n") == 1 and "cannot reach the Dask scheduler" in p.stderr
    assert not out.exists()


@pytest.mark.timeout(300)
def test_a_recorder_kill_in_a_sweep_cuts_each_runs_file_as_fleet_run_inprocess_does(tmp_path):
    """A recorded sweep run whose recorder is killed leaves the file a killed recorder leaves (no
    footer, read back as recovered, its states ending near the kill), message for message the file
    `fleet run --engine inprocess` leaves for the same drawn scenario."""
    from fleet.faults import fault_step
    from fleet.scenario_toml import parse_scenario
    from logging_tools.mcap_io import raw_messages, read_run

    (tmp_path / "base.toml").write_text(PAPER + '\n[[faults]]\nkind = "recorder_kill"\nt = 2.0\n')
    f = tmp_path / "rk.toml"
    f.write_text(LONGER.format(name="rk", samples=2, duration=4.0))
    p = fleet("sweep", str(f), "--workers", "1", "--out", str(tmp_path / "runs"), "--record", "all", timeout=240)
    assert p.returncode == 0, p.stdout + p.stderr
    for i in (0, 1):
        rd = tmp_path / "runs" / "rk" / "runs" / str(i)
        sc = parse_scenario((rd / "scenario.toml").read_text())
        data = read_run(rd / "run.mcap", quiet=True)
        assert data.recovered  # cut, not closed: no summary, no footer
        cut = fault_step(2.0, sc.timing.dt)
        assert all(0 < len(s.state_step) <= cut + 1 for s in data.ships.values())
        assert not [e for e in data.events if e.kind == "run_ended"]
        single = fleet("run", str(rd / "scenario.toml"), "--engine", "inprocess", "--quiet",
                       "--out", str(tmp_path / "single" / str(i)), "--run-name", sc.name, timeout=240)
        assert single.returncode == 0, single.stdout + single.stderr
        alone = raw_messages(tmp_path / "single" / str(i) / sc.name / "run.mcap")
        swept = raw_messages(rd / "run.mcap")
        assert set(alone) == set(swept) and all(alone[k] == swept[k] for k in alone)


@pytest.mark.timeout(60)
def test_a_field_written_out_at_its_default_keeps_the_study_resumable_and_a_changed_value_does_not(tmp_path):
    # a newer release writes fields an older one did not know; at their defaults the study is the same
    f = write_sweep(tmp_path, SMALL, name="fp", seed=3)
    sweep = load_sweep(f)
    same = sweep.fingerprint()
    # what the digest covers names no table the base leaves at its defaults: a field a newer release
    # adds with a default that keeps the old behaviour cannot change it
    covered = non_default_fields(sweep.runs[0].scenario)
    assert "recording" not in covered and "sea" not in covered and "leader" in covered
    (tmp_path / "base.toml").write_text(PAPER + "\n[recording]\nguidance_every = 1\n")
    assert load_sweep(f).fingerprint() == same
    (tmp_path / "base.toml").write_text(PAPER + "\n[recording]\nguidance_every = 2\n")
    assert load_sweep(f).fingerprint() != same
    (tmp_path / "base.toml").write_text(PAPER.replace("speed = 0.25", "speed = 0.26", 1))
    assert PAPER.count("speed = 0.25") == 1 and load_sweep(f).fingerprint() != same


@pytest.mark.timeout(60)
def test_a_results_file_from_before_a_column_existed_is_resumed_with_its_rows_kept(local_sweep, tmp_path):
    # a study started by an earlier release, before `settled_p95_m` was a column: resuming it keeps
    # every row as it was, under the new header, that cell empty; a column this sweep lacks is refused
    d, f, p = local_sweep
    assert p.returncode == 0, p.stdout + p.stderr
    out = tmp_path / "runs"
    shutil.copytree(d / "runs" / "small", out / "small", ignore=shutil.ignore_patterns("runs"))
    csv_path = out / "small" / "results.csv"
    rows = rows_of(out, "small")
    columns = list(rows[0])
    with open(csv_path, "w", newline="") as fh:
        old = csv.DictWriter(fh, fieldnames=[c for c in columns if c != "settled_p95_m"], lineterminator="\n")
        old.writeheader()
        old.writerows({k: v for k, v in r.items() if k != "settled_p95_m"} for r in rows)
    again = fleet("sweep", str(f), "--workers", "1", "--out", str(out), "--resume")
    assert again.returncode == 0, again.stdout + again.stderr
    assert f"({len(rows)} done before, 0 to run)" in again.stdout
    assert "settled_p95_m" in again.stderr and "Traceback" not in again.stderr
    kept = rows_of(out, "small")
    assert list(kept[0]) == columns
    assert without_wall(kept) == {k: {**v, "settled_p95_m": ""} for k, v in without_wall(rows).items()}
    with open(csv_path, "w", newline="") as fh:
        other = csv.DictWriter(fh, fieldnames=[*columns, "somebody_elses"], lineterminator="\n")
        other.writeheader()
        other.writerows(rows)
    refused = fleet("sweep", str(f), "--workers", "1", "--out", str(out), "--resume")
    assert refused.returncode == exitcodes.BAD_INPUT and "holds another study" in refused.stderr
