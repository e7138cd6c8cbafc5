"""A rogue participant against a real authenticated run (`fleet run`, real processes, real sessions).

Without credentials it cannot open a client session to the hub, and a peer session that keeps trying
can neither read nor publish anything. With vessel 1's credentials (as a compromised vessel host
would have them) it cannot publish on ship 2's keys, on ship 1's state, on the events or the clock,
cannot declare another member's liveliness token, cannot answer the scenario query, and reads only
what vessel 1 may read. In every case the recorded states, commands and guidance equal the in-process
engine's (a clean run) byte for byte, and the run exits 0 with nothing lost and no bad message counted
(the forged messages never reached the plant's own checks).
"""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgspec
import pytest
import zenoh
from fleetrun import ROOT, assert_same_bytes, inprocess_bytes, paper_scenario, run_dir, summary

from fleet import messages as m
from fleet.scenario_toml import load_scenario
from launch import exitcodes
from launch.security import configure_node, load_credentials
from launch.zsession import free_port, make_config

MARK = "ROGUE"  # in every forged message that can carry text


def _forgeries(run: str) -> list[tuple[str, bytes]]:
    """Valid, decodable messages a rogue would send to steer the fleet."""
    k = m.Keys(run)
    ev = lambda kind, detail: m.encode(m.Event(m.SCHEMA_VERSION, 1.0, kind, 1, detail, 100))  # noqa: E731
    return [
        (k.cmd(2), m.encode(m.Command(m.SCHEMA_VERSION, 2, 100, 1.0, (1e6, 0.0, 0.0)))),
        (k.state(1), m.encode(m.ShipState(m.SCHEMA_VERSION, 1, 100, 1.0, (500.0, 500.0, 0.0), (0.0, 0.0, 0.0)))),
        (k.state(2), m.encode(m.ShipState(m.SCHEMA_VERSION, 2, 100, 1.0, (500.0, 500.0, 0.0), (0.0, 0.0, 0.0)))),
        (k.guidance(2), MARK.encode()),
        (f"{k.root}/ship/2/extra", MARK.encode()),
        (k.clock, m.encode(m.Clock(m.SCHEMA_VERSION, 100000, 1000.0, "lockstep"))),
        (k.stats, MARK.encode()),
        (k.events, ev("run_ended", {"by": MARK})),
        (k.events, ev("fault_due", {"action": "recorder_kill", "index": 0, "by": MARK})),
        (k.events, ev("fault_due", {"action": "kill", "index": 0, "by": MARK})),
        (k.events, ev("fault_applied", {"action": "kill", "index": 0, "by": MARK})),
    ]


class Rogue:
    """A hostile participant: one session (ears) listens to everything it can, another (mouth)
    serves the scenario, declares other members' liveliness tokens and sprays forgeries until
    stopped. Two sessions, so that what the ears hear came through the hub, not from the mouth."""

    def __init__(self, ears: zenoh.Session, mouth: zenoh.Session, run: str):
        self.ears, self.mouth, self.run = ears, mouth, run
        self.heard: list[str] = []
        self.tokens_heard: list[str] = []
        self.queries_answered = 0
        self.stop = threading.Event()
        k = m.Keys(run)
        # wildcards, and each key on its own (a declaration wider than a member's keys is refused
        # whole, so the narrow ones are what would leak)
        keys = ["**", f"{k.root}/**", k.clock, k.stats, k.events, k.scenario,
                *(f(i) for i in (1, 2, 3) for f in (k.state, k.cmd, k.guidance))]
        self.subs = [ears.declare_subscriber(key, lambda smp: self.heard.append(str(smp.key_expr))) for key in keys]
        self.subs += [ears.liveliness().declare_subscriber(
            key, lambda smp: self.tokens_heard.append(str(smp.key_expr)), history=True)
            for key in ("**", f"{k.root}/alive/**", k.alive("plant", 0), k.alive("recorder", "*"),
                        *(k.alive("vessel", i) for i in (1, 2, 3)))]
        self.queryable = mouth.declare_queryable(k.scenario, self._answer)
        # tokens that would hide a killed member, stand in for the plant or recorder, or add a member
        self.tokens = [mouth.liveliness().declare_token(k.alive(r, i))
                       for r, i in (("vessel", 2), ("vessel", 3), ("vessel", 9), ("plant", 0), ("plant", 1),
                                    ("recorder", 0), ("recorder", 1))]
        self.forged = _forgeries(run)
        self.thread = threading.Thread(target=self._spray, daemon=True)
        self.thread.start()

    def _answer(self, q: zenoh.Query) -> None:
        self.queries_answered += 1
        q.reply(q.key_expr, f'name = "{MARK}"'.encode())

    def _spray(self) -> None:
        while not self.stop.is_set():
            for key, data in self.forged:
                self.mouth.put(key, data)
            time.sleep(0.02)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        self.ears.close()
        self.mouth.close()


def _client(hub: str, creds_file: Path | None, mode: str = "client") -> zenoh.Session:
    c = make_config(mode, connect=[hub])
    configure_node(c, load_credentials(creds_file) if creds_file else None)
    return zenoh.open(c)


def _start_run(tmp_path: Path, run: str) -> tuple[subprocess.Popen, str, Path]:
    scen = paper_scenario(tmp_path, 3.0, name="hostile")
    hub = f"tcp/127.0.0.1:{free_port()}"
    out = tmp_path / "runs"
    p = subprocess.Popen([sys.executable, "-m", "launch.cli", "run", scen, "--out", str(out), "--quiet",
                          "--listen", hub, "--run-name", run], cwd=ROOT, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    return p, hub, out


def _hub_listening(hub: str) -> bool:
    """Something listens on the hub's TCP port (read from /proc: no connection made to it)."""
    port = f"{int(hub.rsplit(':', 1)[1]):04X}"
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            f = line.split()
            if f[3] == "0A" and f[1].rsplit(":", 1)[1] == port:  # 0A: LISTEN
                return True
    return False


def _wait_for(pred, timeout: float = 60.0, what: str = "") -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)


def _finish_and_check(p: subprocess.Popen, out: Path, run: str, scen_path: Path) -> dict:
    """The run exits as a clean one does, and its recording is the clean run's, byte for byte."""
    stdout, stderr = p.communicate(timeout=120)
    assert p.returncode == 0, f"{stdout}\n{stderr}"
    d = run_dir(out)
    s = summary(d)
    assert s["completed"] and not s["interrupted"]
    assert s["lost_from_vessels"] in ({}, None, [])  # noqa: PLR6201
    assert not s.get("faults_applied")  # no forged fault order was obeyed
    bad = s["plant"]["bad_messages"]
    assert sum(bad.values()) == 0, bad  # nothing forged even reached the plant's own checks
    assert not (d / ".auth").exists()  # the run's credentials are gone with its hub
    sc, _ = load_scenario(scen_path)
    got = assert_same_bytes(d / "run.mcap", inprocess_bytes(sc, run), run, sc.ship_ids)
    for key, payloads in got.items():
        # the run's keys and the recorder's own Foxglove channels, nothing a rogue could add
        assert (key.startswith(f"fleet/{run}/") or key.startswith("foxglove/")) and "/extra" not in key, key
        assert not any(MARK.encode() in b for b in payloads), key
    ev_kinds = {msgspec.json.decode(b)["kind"] for b in got[m.Keys(run).events]}
    assert "fault_due" not in ev_kinds and "fault_applied" not in ev_kinds
    return s


@pytest.mark.timeout(240)
def test_without_credentials_a_rogue_gets_nowhere(tmp_path):
    run = "nocreds"
    p, hub, out = _start_run(tmp_path, run)
    rogue = None
    try:
        # a client session is refused outright (it also fails while the hub is not up: wait for the
        # run's own files to know the hub is there)
        _wait_for(lambda: out.exists() and any((d / ".auth").exists() for d in out.iterdir()), what="the run")
        _wait_for(lambda: _hub_listening(hub), what="the hub to listen")
        with pytest.raises(zenoh.ZError):
            _client(hub, None)
        # so is one with made-up credentials
        fake = tmp_path / "fake.json"
        fake.write_text(json.dumps({"user": "vessel-1", "password": "x" * 32}))
        fake.chmod(0o600)
        with pytest.raises(zenoh.ZError):
            _client(hub, fake)
        # and a node started by hand without credentials says so in one line, exit code NETWORK
        node = subprocess.run([sys.executable, "-m", "launch.cli", "vessel", "--connect", hub, "--run", run,
                               "--ship", "1"], cwd=ROOT, capture_output=True, text=True, timeout=60,
                              env={k: v for k, v in os.environ.items() if k != "FLEET_CREDENTIALS"})
        assert node.returncode == exitcodes.NETWORK, node.stderr
        assert node.stderr.strip().count("\n") == 0 and "credentials" in node.stderr and "Traceback" not in node.stderr
        # a peer session opens (a peer keeps retrying its links) but reaches nobody
        rogue = Rogue(_client(hub, None, mode="peer"), _client(hub, None, mode="peer"), run)
        s = _finish_and_check(p, out, run, Path(tmp_path / "hostile.toml"))
        assert rogue.heard == [] and rogue.tokens_heard == [] and rogue.queries_answered == 0
    finally:
        if rogue is not None:
            rogue.close()
        if p.poll() is None:
            p.kill()
            p.wait()
    assert s["completed"]


@pytest.mark.timeout(240)
def test_with_vessel_1s_credentials_a_rogue_steers_nothing(tmp_path):
    run = "stolen"
    p, hub, out = _start_run(tmp_path, run)
    rogue = observer = None
    try:
        creds: list[Path] = []

        def have_creds() -> bool:
            creds[:] = list(out.glob("*/.auth/vessel-1.json")) if out.exists() else []
            return bool(creds)

        _wait_for(have_creds, what="vessel 1's credentials")
        auth_dir = creds[0].parent
        assert stat.S_IMODE(auth_dir.stat().st_mode) == 0o700
        assert {stat.S_IMODE(f.stat().st_mode) for f in auth_dir.iterdir()} == {0o600}
        _wait_for(lambda: _hub_listening(hub), what="the hub to listen")  # the file is complete: written before
        k = m.Keys(run)
        # an observer with the plant's rights sees every member's token, and no forged one
        observed: set[str] = set()
        observer = _client(hub, auth_dir / "plant.json")
        watch = observer.liveliness().declare_subscriber(f"{k.root}/alive/**",
                                                         lambda smp: observed.add(str(smp.key_expr)), history=True)
        rogue = Rogue(_client(hub, creds[0]), _client(hub, creds[0]), run)
        # the scenario query is answered by the run alone, never by the rogue's queryable (asked
        # again until the launcher's queryable is up)
        replies: list[bytes] = []
        with _client(hub, creds[0]) as asker:
            deadline = time.monotonic() + 30.0
            while not replies and time.monotonic() < deadline:
                replies = [r.ok.payload.to_bytes() for r in asker.get(k.scenario, timeout=3.0) if r.ok]
                time.sleep(0.1)
        assert len(replies) == 1 and MARK.encode() not in replies[0], replies
        assert rogue.queries_answered == 0
        _finish_and_check(p, out, run, Path(tmp_path / "hostile.toml"))
        # it read exactly what vessel 1 may read: its ship's states and the events
        assert set(rogue.heard) == {k.state(1), k.events}, set(rogue.heard)
        # of the tokens, only the plant's and the recorder's, which vessel 1 watches
        assert k.alive("plant", 0) in rogue.tokens_heard
        assert set(rogue.tokens_heard) <= {k.alive("plant", 0), k.alive("recorder", 0)}, set(rogue.tokens_heard)
        assert observed == {k.alive("plant", 0), k.alive("recorder", 0), *(k.alive("vessel", i) for i in (1, 2, 3))}
        watch.undeclare()
    finally:
        if observer is not None:
            observer.close()
        if rogue is not None:
            rogue.close()
        if p.poll() is None:
            p.kill()
            p.wait()


def test_credentials_files_are_private_and_checked(tmp_path):
    from launch.security import generate, run_roles

    auth = generate(tmp_path / "a", "r", run_roles([[1], [2, 3]]))
    assert stat.S_IMODE(auth.directory.stat().st_mode) == 0o700
    assert sorted(auth.credentials) == ["plant", "recorder", "vessel-1", "vessel-2-3"]
    assert {stat.S_IMODE(f.stat().st_mode) for f in auth.directory.iterdir()} == {0o600}
    users = [ln.split(":")[0] for ln in auth.dictionary.read_text().splitlines()]
    assert users == ["plant", "recorder", "vessel-1", "vessel-2-3"]
    passwords = {load_credentials(f).password for f in auth.credentials.values()}
    assert len(passwords) == 4  # one secret each
    with pytest.raises(FileExistsError):
        generate(tmp_path / "a", "r", run_roles([[1]]))  # never over an earlier run's files
    f = auth.credentials["vessel-1"]
    f.chmod(0o640)
    with pytest.raises(ValueError, match="readable by its owner only"):
        load_credentials(f)
    for text, rule in (("{", "not JSON"), ('{"user": "a/b", "password": "' + "x" * 20 + '"}', r"\$\.user"),
                       ('{"user": "a", "password": "short"}', r"\$\.password"), ("[]", r"\$\.user")):
        g = tmp_path / "bad.json"
        g.unlink(missing_ok=True)
        g.write_text(text)
        g.chmod(0o600)
        with pytest.raises(ValueError, match=rule):
            load_credentials(g)
    with pytest.raises(ValueError, match="No such file"):
        load_credentials(tmp_path / "none.json")


def test_an_authenticated_run_refuses_peer_nodes_in_one_line(tmp_path):
    p = subprocess.run([sys.executable, "-m", "launch.cli", "run", "--node-mode", "peer", "--duration", "1",
                        "--out", str(tmp_path)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode == exitcodes.USAGE and "--no-auth" in p.stderr and p.stderr.count("\n") == 1
    assert not any(tmp_path.iterdir())  # nothing started, nothing written
