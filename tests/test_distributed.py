"""The distributed fleet: real processes, a real Zenoh hub, a real recorder."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from fleetrun import (
    ROOT,
    assert_same_bytes,
    fleet,
    inprocess_bytes,
    node_counts,
    realtime_run,
    run_dir,
    skip_unless_kept_up,
    summary,
    undocumented_report_fields,
    wait_for_progress,
)
from mcap.reader import make_reader

from fleet.messages import Keys
from launch.zsession import free_port
from logging_tools.mcap_io import read_run

DURATION = "20"


@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory, paper):
    out = tmp_path_factory.mktemp("dist")
    p = fleet("run", "--duration", DURATION, "--out", str(out), "--quiet")
    return run_dir(out), p


def test_distributed_lockstep_equals_inprocess_byte_for_byte(lockstep_run, paper):
    d, _ = lockstep_run
    sc, _ = paper
    run = summary(d)["run"]
    sent = inprocess_bytes(sc, run, 2000)
    got = assert_same_bytes(d / "run.mcap", sent, run, sc.ship_ids)
    assert all(len(got[f"fleet/{run}/ship/{s}/state"]) == 2001 for s in sc.ship_ids)


def test_recorded_log_time_is_simulation_time_in_order_and_publish_time_the_receive_wall_time(lockstep_run):
    """Messages reach the recorder from many publishers in wall-clock order; the file still holds them
    in simulation-time order on every channel and across the file, as the mcap library reads it."""
    from test_mcap_for_tools import assert_log_time_order

    d, _ = lockstep_run
    msgs = assert_log_time_order(d / "run.mcap")
    with open(d / "run.mcap", "rb") as f:
        meta = {r.name: r.metadata for r in make_reader(f).iter_metadata()}
    started = int(meta["fleetsim"]["started_wall_ns"])
    ended = (d / "run.mcap").stat().st_mtime_ns
    assert all(started <= pub <= ended for _, _, pub, _ in msgs)
    for topic, log_t, _, data in msgs:
        if topic.endswith("/state") or topic == "clock":  # the plant's own: logged at their own time
            doc = json.loads(data)
            assert log_t == doc["step"] * 10_000_000, topic
    assert msgs[-1][1] == int(DURATION) * 10**9


def test_every_vessel_is_its_own_process_and_hears_only_its_own_ship(lockstep_run):
    d, _ = lockstep_run
    s = summary(d)
    pids = s["pids"]
    vessel_pids = [pids[f"vessel-{i}"] for i in (1, 2, 3)]
    assert len(set(vessel_pids)) == 3
    assert len(set(pids.values())) == len(pids) == 5  # plant, recorder, 3 vessels
    run = s["run"]
    for i in (1, 2, 3):
        log = (d / "logs" / f"vessel-{i}.log").read_text()
        line = next(ln for ln in log.splitlines() if "subscribed to" in ln)
        subs = eval(line.split("subscribed to ", 1)[1])  # the list of keys the vessel declared
        assert subs == [f"fleet/{run}/ship/{i}/state", f"fleet/{run}/events"]
    assert all(code == 0 for code in s["exit_codes"].values()), s["exit_codes"]


def test_recorder_has_every_message_that_was_published(lockstep_run):
    d, _ = lockstep_run
    counts = node_counts(d)
    with open(d / "run.mcap", "rb") as f:
        summ = make_reader(f).get_summary()
    in_file = {f"fleet/{summary(d)['run']}/{ch.topic}": summ.statistics.channel_message_counts.get(cid, 0)
               for cid, ch in summ.channels.items() if not ch.topic.startswith("foxglove/")}  # relative topics
    published: dict[str, int] = {}
    for node in ("plant", "vessel-1", "vessel-2", "vessel-3"):
        for key, n in counts[node]["published"].items():
            published[key] = published.get(key, 0) + n
    assert published, counts
    for key, n in published.items():
        if key.endswith("/events"):
            continue  # the plant's last event is counted after it is sent; launcher events too
        assert in_file[key] == n, key
    assert counts["recorder"]["received"] == in_file
    assert summary(d)["lost_messages"] == {}  # the report's own check, from the log alone
    assert not undocumented_report_fields(summary(d))  # docs/report-json.md lists every field
    assert summary(d)["lost_from_vessels"] == {}  # the launcher's, from the vessels' own counts
    assert "messages lost between the vessels and the recorder: none" in lockstep_run[1].stdout


def test_what_a_node_published_and_the_file_lacks_is_reported_per_key():
    from logging_tools.report import format_report, unrecorded

    published = {"fleet/r/ship/1/cmd": 101, "fleet/r/ship/3/cmd": 101, "fleet/r/ship/2/state": 5,
                 "fleet/r/events": 9}
    recorded = {"fleet/r/ship/1/cmd": 101, "fleet/r/ship/3/cmd": 100, "fleet/r/ship/2/state": 8}
    lost = unrecorded(published, recorded)
    assert lost == {"fleet/r/ship/3/cmd": 1}  # more in the file than published (injected) is no loss
    text = format_report({"run": "r", "scenario": "paper", "engine": "distributed", "mode": "lockstep", "steps": 100,
                          "ships": [], "lost_from_vessels": lost})
    assert "messages lost between the vessels and the recorder: fleet/r/ship/3/cmd 1" in text


def test_realtime_mode_runs_and_latencies_are_plausible(tmp_path, paper):
    realtime_run(tmp_path, "--mode", "realtime", "--duration", "4", "--quiet")
    d = run_dir(tmp_path)
    data = read_run(d / "run.mcap")
    assert len(data.stats) == 401  # one per step
    s = summary(d)
    skip_unless_kept_up(s)  # answers in time and the wall time need a machine that keeps real time
    lat = np.array([x for s in data.stats for x in s.latency_ms])
    on_time = sum(1 for s in data.stats for a in s.answered if a == s.step)
    assert on_time > 0.9 * 3 * 401  # nearly every step answered in time
    # every answer is timed once, late ones too (against the state it answers, not the step it came in)
    answers = [(ship, a, s.step) for s in data.stats for ship, a in zip(s.ships, s.answered, strict=True)]
    assert len(answers) == len(lat) == len({(ship, a) for ship, a, _ in answers})
    assert all(a <= k for _, a, k in answers) and len(answers) > 0.99 * 3 * 401
    assert 0.01 < np.median(lat) < 10.0  # a state -> command round trip through the hub, in ms
    assert s["timing"]["late_share"] < 0.05
    # the run took about its simulated duration in wall time (100 Hz, speed 1)
    assert 3.5 < s["plant"]["wall_s"] < 6.0


def test_sigint_stops_the_whole_fleet_cleanly(tmp_path):
    p = subprocess.Popen([sys.executable, "-m", "launch.cli", "run", "--out", str(tmp_path)], cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_for_progress(p, 2.0)  # under way: 200 steps, each a clock, a stats and three states and commands
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 130, err
    d = run_dir(tmp_path)
    with open(d / "run.mcap", "rb") as f:  # a valid file, footer and all
        summ = make_reader(f).get_summary()
    assert summ.statistics.message_count > 100
    s = summary(d)
    assert s["interrupted"] is True
    for pid in s["pids"].values():
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
    assert "Traceback" not in err


def test_a_vessel_that_dies_is_reported_with_its_exit_code_and_log(tmp_path):
    name = f"dies{os.getpid()}"
    p = subprocess.Popen([sys.executable, "-m", "launch.cli", "run", "--out", str(tmp_path), "--duration", "60",
                          "--run-name", name], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    for _ in range(200):  # progress lines come once a second; the fleet is up within a few
        if p.stderr.readline().startswith("t = "):
            break
    ps = subprocess.run(["pgrep", "-f", f"launch.cli vessel .*--run {name} .*--ship 2"], capture_output=True,
                        text=True)
    (pid,) = [int(x) for x in ps.stdout.split()]
    os.kill(pid, signal.SIGKILL)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 1
    assert f"error: vessel-2 (pid {pid}) died unexpectedly with signal 9; last lines of" in err
    assert "vessel [2]: subscribed to" in err  # the tail of its log
    assert "lost at" in out  # the run went on without it and says so
    s = summary(run_dir(tmp_path))
    assert s["ships"][1]["status"] == "lost" and s["ships"][1]["status_detail"].startswith("lost at")


def test_node_commands_fail_with_a_clear_error(tmp_path):
    port = free_port()
    cases = [
        (["vessel", "--connect", f"tcp/127.0.0.1:{port}", "--run", "x", "--ship", "a"], "--ship takes ship ids", 2),
        (["plant", "--connect", f"tcp/127.0.0.1:{port}", "--run", "x", "--scenario", "nope.toml"],
         "cannot read scenario file", 4),  # bad input
        (["record", "--connect", f"tcp/127.0.0.1:{port}", "--run", "x", "--out", str(tmp_path / "r.mcap")],
         "cannot reach the hub at", 6),  # a client with no hub fails at once: network
        (["run", "--listen", "tcp/nonsense", "--out", str(tmp_path / "runs")], "cannot open the hub", 6),  # network
    ]
    for args, message, code in cases:
        p = subprocess.run([sys.executable, "-m", "launch.cli", *args], cwd=ROOT, capture_output=True, text=True,
                           timeout=60)
        assert p.returncode == code, (args, p.stderr)
        assert message in p.stderr and "Traceback" not in p.stderr, (args, p.stderr)
    assert not (tmp_path / "runs").exists()  # nothing left behind by the failed run


def test_process_faults_with_grouped_vessels_are_refused(tmp_path):
    text = (ROOT / "scenarios" / "fault_kill_restart.toml").read_text()
    f = tmp_path / "kr.toml"
    f.write_text(text)
    p = subprocess.run([sys.executable, "-m", "launch.cli", "run", str(f), "--vessels-per-process", "3", "--out",
                        str(tmp_path / "runs")], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "--vessels-per-process 1" in p.stderr


def test_nodes_started_by_hand_leave_when_the_plant_dies(tmp_path):
    from fleet import messages as fm

    port = free_port()
    hub_ep = f"tcp/127.0.0.1:{port}"
    run = f"byhand{os.getpid()}"
    base = [sys.executable, "-m", "launch.cli"]
    procs = {}
    watch = None
    try:
        procs["hub"] = subprocess.Popen(base + ["hub", "--listen", hub_ep], cwd=ROOT)
        watch = wait_for_session(hub_ep)  # the hub is up once a client can open a session to it
        clock = {"step": -1}
        sub = watch.declare_subscriber(Keys(run).clock, lambda smp: clock.update(
            step=max(clock["step"], fm.decode("clock", smp.payload.to_bytes()).step)))
        procs["plant"] = subprocess.Popen(base + ["plant", "--connect", hub_ep, "--run", run, "--scenario",
                                                  str(ROOT / "scenarios" / "paper.toml"), "--quiet"], cwd=ROOT)
        procs["record"] = subprocess.Popen(base + ["record", "--connect", hub_ep, "--run", run, "--out",
                                                   str(tmp_path / "run.mcap")], cwd=ROOT, stdout=subprocess.DEVNULL)
        for i in (1, 2, 3):
            procs[f"v{i}"] = subprocess.Popen(base + ["vessel", "--connect", hub_ep, "--run", run, "--ship", str(i)],
                                              cwd=ROOT, stdout=subprocess.DEVNULL)
        # under way: 300 lockstep steps, each a clock, a stats and three states, commands and guidance
        wait_until(lambda: clock["step"] >= 300 or any(p.poll() is not None for p in procs.values()), 240)
        assert clock["step"] >= 300, {n: p.poll() for n, p in procs.items()}
        procs["plant"].kill()
        for name in ("record", "v1", "v2", "v3"):
            assert procs[name].wait(timeout=60) == 0, name  # each notices and leaves cleanly
        del sub
    finally:
        if watch is not None:
            watch.close()
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
    with open(tmp_path / "run.mcap", "rb") as fh:  # the recorder finished its file: 300 steps, 11 messages each
        assert make_reader(fh).get_summary().statistics.message_count > 1000


def wait_until(cond, timeout: float) -> None:
    """Poll `cond` until true; the timeout only stops a broken run."""
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


def wait_for_session(hub_ep: str, timeout: float = 60.0):
    import zenoh

    from launch.zsession import make_config

    deadline = time.monotonic() + timeout
    while True:
        try:
            return zenoh.open(make_config("client", connect=[hub_ep]))
        except zenoh.ZError:
            assert time.monotonic() < deadline, "the hub never came up"
            time.sleep(0.1)


def test_a_vessel_declares_itself_alive_only_once_it_sees_a_recorder(tmp_path):
    """The plant starts when every vessel's token is up, and a vessel's first answer must reach the
    recorder: so a vessel waits for a recorder's token before declaring its own (at most
    --recorder-wait seconds, then it says so and goes on)."""
    from launch.zsession import open_hub

    hub_ep = f"tcp/127.0.0.1:{free_port()}"
    run = f"recwait{os.getpid()}"
    keys = Keys(run)
    hub = open_hub(hub_ep)
    text = (ROOT / "scenarios" / "paper.toml").read_text()
    alive: list[tuple[str, float]] = []
    procs = []
    try:
        asked = []

        def answer(query) -> None:
            query.reply(keys.scenario, text.encode())
            asked.append(1)

        q = hub.declare_queryable(keys.scenario, answer)
        lv = hub.liveliness().declare_subscriber(f"{keys.root}/alive/vessel/*",
                                                 lambda s: alive.append((str(s.key_expr), time.monotonic())))
        base = [sys.executable, "-m", "launch.cli", "vessel", "--connect", hub_ep, "--run", run]
        # ship 1 would wait far longer than this test runs: if it declares itself, the recorder made it
        waiting = subprocess.Popen(base + ["--ship", "1", "--recorder-wait", "3600"], cwd=ROOT,
                                   stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        impatient = subprocess.Popen(base + ["--ship", "2", "--recorder-wait", "1"], cwd=ROOT,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        procs = [waiting, impatient]
        # ship 2 gives up waiting and declares itself; ship 1, which asked for the scenario too, still waits
        wait_until(lambda: len(alive) >= 1 and len(asked) >= 2, 120)
        assert [k for k, _ in alive] == [keys.alive("vessel", 2)]
        token = hub.liveliness().declare_token(keys.alive("recorder", 0))
        wait_until(lambda: len(alive) >= 2, 120)
        assert [k for k, _ in alive] == [keys.alive("vessel", 2), keys.alive("vessel", 1)]
        _ = (q, lv, token)
    finally:
        for p in procs:
            p.terminate()
        outs = [p.communicate(timeout=20)[0] for p in procs]
        hub.close()
    assert "no recorder seen" not in outs[0]
    assert "vessel: no recorder seen after 1 s; going on (its answers may go unrecorded)" in outs[1]
