"""Several hosts: hub, plant and recorder in one network namespace, each vessel in its own,
joined by veth pairs. Nothing but the veth links connects them (no shared loopback). The commands are
the README's: a TLS hub that admits only the run's users, each node with its own credentials file."""

import os
import shutil
import subprocess
import sys
import time

import pytest
from fleetrun import ROOT, assert_same_bytes, inprocess_bytes

from fleet.scenario_toml import load_scenario
from launch.exitcodes import NETWORK

PORT = 17801


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True)


def _can_use_netns() -> str | None:
    if os.geteuid() != 0:
        return "needs root to create network namespaces"
    if shutil.which("ip") is None:
        return "needs iproute2 (`ip`)"
    probe = f"fsprobe{os.getpid()}"
    p = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if p.returncode != 0:
        return f"`ip netns add` not permitted here: {p.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


@pytest.fixture
def hosts():
    reason = _can_use_netns()
    if reason:
        pytest.skip(reason)
    tag = str(os.getpid() % 10000)
    hub = f"fshub{tag}"
    vessels = [f"fsv{tag}_{i}" for i in (1, 2, 3)]
    made: list[str] = []
    try:
        for ns in [hub, *vessels]:
            _ip("netns", "add", ns)
            made.append(ns)
            _ip("-n", ns, "link", "set", "lo", "up")
        for i, ns in enumerate(vessels, start=1):
            a, b = f"fh{tag}{i}", f"fv{tag}{i}"
            _ip("link", "add", a, "type", "veth", "peer", "name", b)
            _ip("link", "set", a, "netns", hub)
            _ip("link", "set", b, "netns", ns)
            _ip("-n", hub, "addr", "add", f"10.77.{i}.1/30", "dev", a)
            _ip("-n", ns, "addr", "add", f"10.77.{i}.2/30", "dev", b)
            _ip("-n", hub, "link", "set", a, "up")
            _ip("-n", ns, "link", "set", b, "up")
        yield hub, vessels
    finally:
        for ns in made:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def _node(ns: str, *args: str, log) -> subprocess.Popen:
    return subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, "-m", "launch.cli", *args], cwd=ROOT,
                            stdout=log, stderr=subprocess.STDOUT)


def test_fleet_across_network_namespaces(hosts, tmp_path):
    hub_ns, vessel_ns = hosts
    sc_text = (ROOT / "scenarios" / "paper.toml").read_text().replace("duration = 200.0", "duration = 5.0")
    scen = tmp_path / "paper5.toml"
    scen.write_text(sc_text)
    run = "multihost"
    procs: list[subprocess.Popen] = []
    logs = {}

    def start(name, ns, *args):
        logs[name] = open(tmp_path / f"{name}.log", "wb")
        procs.append(_node(ns, *args, log=logs[name]))
        return procs[-1]

    auth, tls = tmp_path / "auth", tmp_path / "tls"
    names = [a for i in (1, 2, 3) for a in ("--tls-name", f"10.77.{i}.1")]
    try:
        start("hub", hub_ns, "hub", "--listen", f"tls/0.0.0.0:{PORT}", "--auth", str(auth), "--run", run,
              "--vessels", "1", "2", "3", "--make-tls", str(tls), "--tls-name", "127.0.0.1", *names)
        deadline = time.monotonic() + 60
        while b"listening" not in (tmp_path / "hub.log").read_bytes():
            assert time.monotonic() < deadline and procs[0].poll() is None, (tmp_path / "hub.log").read_text()
            time.sleep(0.1)
        local = f"tls/127.0.0.1:{PORT}"
        ca = ["--tls-ca", str(tls / "ca.pem")]
        # without credentials a node is refused, in one line (the same from a vessel's host)
        for ns, ep in ((hub_ns, local), (vessel_ns[0], f"tls/10.77.1.1:{PORT}")):
            refused = subprocess.run(["ip", "netns", "exec", ns, sys.executable, "-m", "launch.cli", "vessel",
                                      "--connect", ep, "--run", run, "--ship", "1", *ca], cwd=ROOT,
                                     capture_output=True, text=True, timeout=60)
            assert refused.returncode == NETWORK and "requires credentials" in refused.stderr, refused.stderr
        plant = start("plant", hub_ns, "plant", "--connect", local, "--run", run, "--scenario", str(scen), "--quiet",
                      "--credentials", str(auth / "plant.json"), *ca)
        rec = start("recorder", hub_ns, "record", "--connect", local, "--run", run, "--out", str(tmp_path / "run.mcap"),
                    "--credentials", str(auth / "recorder.json"), *ca)
        for i, ns in enumerate(vessel_ns, start=1):
            # the only way from a vessel's namespace to the hub is its veth link
            start(f"vessel{i}", ns, "vessel", "--connect", f"tls/10.77.{i}.1:{PORT}", "--run", run, "--ship", str(i),
                  "--credentials", str(auth / f"vessel-{i}.json"), *ca)
        assert plant.wait(timeout=180) == 0, (tmp_path / "plant.log").read_text()
        assert rec.wait(timeout=60) == 0, (tmp_path / "recorder.log").read_text()
        # The hub is still up: from a vessel's namespace it answers on the veth address and nowhere
        # else (the namespace's own loopback has nothing), so the traffic crossed the veth links.
        probe = f"import socket, sys; socket.create_connection((sys.argv[1], {PORT}), timeout=1)"
        via_veth = subprocess.run(["ip", "netns", "exec", vessel_ns[0], sys.executable, "-c", probe, "10.77.1.1"],
                                  capture_output=True)
        via_loopback = subprocess.run(["ip", "netns", "exec", vessel_ns[0], sys.executable, "-c", probe,
                                       "127.0.0.1"], capture_output=True)
        assert via_veth.returncode == 0 and via_loopback.returncode != 0
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
        for f in logs.values():
            f.close()
    sc, _ = load_scenario(scen)
    assert_same_bytes(tmp_path / "run.mcap", inprocess_bytes(sc, run), run, sc.ship_ids)
