"""Zenoh sessions for fleetsim nodes: explicit endpoints, no multicast scouting, clean shutdown.

Traps handled here (docs/ecosystem-notes.md): a process with a callback subscriber never exits unless its
session is closed, so SIGTERM/SIGINT become SystemExit and `node_session` closes in `finally`; the
default congestion control drops, so every stream that must not lose data is declared BLOCK; a
frozen member is only noticed after *its own* lease, so every node sets a short lease.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import socket
import threading
import time
from collections.abc import Callable, Iterator

import zenoh

from fleet.faults import TOKEN_LEASE_MS
from launch.security import CREDENTIALS_ENV, Credentials, RunAuth, configure_hub, configure_node, load_credentials

LEASE_MS = TOKEN_LEASE_MS  # a frozen member's token vanishes within about one lease after it stops


def add_node_arguments(ap: argparse.ArgumentParser) -> None:
    """What every node takes: the hub to connect to, the run, its Zenoh mode."""
    ap.add_argument("--connect", required=True, help="hub endpoint, e.g. tcp/127.0.0.1:7447")
    ap.add_argument("--run", required=True, help="run name (key prefix fleet/<run>/)")
    ap.add_argument("--node-mode", choices=["client", "peer"], default="client",
                    help="client (through the hub; default across hosts) or peer (direct links)")
    ap.add_argument("--credentials", default=None, metavar="FILE",
                    help=f"credentials for an authenticated hub (JSON, mode 0600; default ${CREDENTIALS_ENV})")
    ap.add_argument("--tls-ca", default=None, metavar="FILE",
                    help="CA certificate that signed the hub's TLS certificate (for a tls/HOST:PORT hub; "
                         "default: none)")


def _number(text: str, zero_ok: bool) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(x) and (x > 0 or (zero_ok and x == 0))):
        raise argparse.ArgumentTypeError(f"must be a finite number {'>=' if zero_ok else '>'} 0, got {text}")
    return x


def positive_number(text: str) -> float:
    """argparse type: a finite number > 0 (a duration, a speed)."""
    return _number(text, zero_ok=False)


def positive_int(text: str) -> int:
    """argparse type: a whole number >= 1 (a count)."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {n}")
    return n


def non_negative_number(text: str) -> float:
    """argparse type: a finite number >= 0 (a wait that may be none)."""
    return _number(text, zero_ok=True)


def make_config(mode: str, listen: list[str] | None = None, connect: list[str] | None = None,
                lease_ms: int | None = LEASE_MS) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    if mode == "client":
        c.insert_json5("scouting/gossip/enabled", "false")
    if mode == "peer" and not listen:
        # Peers only reach each other over their own links: each listens (on loopback when the hub is
        # local, else on every interface) and learns the others through the router's gossip.
        local = all(e.split("/")[1].split(":")[0] in ("127.0.0.1", "localhost") for e in connect or [])
        listen = ["tcp/127.0.0.1:0" if local else "tcp/0.0.0.0:0"]
    c.insert_json5("listen/endpoints", json.dumps(listen or []))
    c.insert_json5("connect/endpoints", json.dumps(connect or []))
    c.insert_json5("timestamping/enabled", "true")
    if lease_ms is not None:
        c.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    return c


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def _raise_exit(signum: int, _frame: object) -> None:
    # Once: a second signal while `finally` blocks close the session would cut that short and leave
    # a process that never exits (its session still open).
    for s in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(s, signal.SIG_IGN)
    raise SystemExit(128 + signum)


def install_signal_handlers() -> None:
    """SIGTERM, SIGINT and SIGHUP raise SystemExit in the main thread, so `finally` blocks close sessions."""
    for s in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(s, _raise_exit)


def node_credentials(auth: argparse.Namespace | None) -> Credentials | None:
    """The credentials a node presents: `--credentials FILE`, else the file named by $FLEET_CREDENTIALS,
    else none (an open hub)."""
    path = getattr(auth, "credentials", None) or os.environ.get(CREDENTIALS_ENV)
    return load_credentials(path) if path else None


@contextlib.contextmanager
def node_session(connect: str, mode: str = "client", lease_ms: int | None = LEASE_MS,
                 auth: argparse.Namespace | None = None) -> Iterator[zenoh.Session]:
    """A node's session to the hub; always closed on the way out. `auth`: the node's parsed arguments
    (`--credentials`, `--tls-ca`); the credentials may also come from $FLEET_CREDENTIALS."""
    if os.environ.get("FLEET_ZENOH_LOG"):
        zenoh.init_log_from_env_or(os.environ["FLEET_ZENOH_LOG"])
    creds = node_credentials(auth)
    if creds is not None and mode != "client":
        raise ValueError("an authenticated node runs with --node-mode client: the hub enforces the access "
                         "rules, and a peer's own links would bypass them")
    config = make_config(mode, connect=[connect], lease_ms=lease_ms)
    configure_node(config, creds, getattr(auth, "tls_ca", None))
    try:
        session = zenoh.open(config)
    except zenoh.ZError as exc:
        who = f"; or it refused user {creds.user!r}" if creds else "; or it requires credentials (--credentials)"
        if connect.startswith("tls/") and not getattr(auth, "tls_ca", None):
            who += "; a tls/ hub needs --tls-ca"
        raise ConnectionError(f"cannot reach the hub at {connect} ({mode} mode){who}: {exc}") from None
    try:
        yield session
    finally:
        session.close()


def open_hub(listen: str, lease_ms: int | None = LEASE_MS, auth: RunAuth | None = None,
             tls_cert: str | None = None, tls_key: str | None = None) -> zenoh.Session:
    """The router session the launcher hosts: nodes connect to it. With `auth`, it admits only the
    run's users, enforces the run's access-control list and drops oversized puts (launch/security.py)."""
    config = make_config("router", listen=[listen], lease_ms=lease_ms)
    configure_hub(config, auth, tls_cert, tls_key)
    return zenoh.open(config)


BLOCK = zenoh.CongestionControl.BLOCK


class Publisher:
    """A Zenoh publisher that never drops (blocking congestion control: lockstep and recording need
    it) and that a closing session does not crash. At the end of a run a subscriber's callback may
    still be answering a sample while its node's session closes under it: that put meets "session
    closed". It is skipped (`put` returns False, `skipped_at_close` counts it), as the run is over
    and nobody is left to hear it; any other error is raised as before."""

    __slots__ = ("_pub", "_session", "key", "skipped_at_close")

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self._session = session
        self._pub = session.declare_publisher(key, congestion_control=BLOCK)
        self.key = key
        self.skipped_at_close = 0

    def put(self, payload: bytes, **kwargs: object) -> bool:
        """Send `payload`; False if the session had closed (nothing sent)."""
        try:
            self._pub.put(payload, **kwargs)
        except zenoh.ZError:
            if not self._session.is_closed():
                raise
            self.skipped_at_close += 1
            return False
        return True

    def undeclare(self) -> None:
        if not self._session.is_closed():
            self._pub.undeclare()


def publisher(session: zenoh.Session, key: str) -> Publisher:
    """Every node's publisher (see `Publisher`): the one place a publish meets a closing session."""
    return Publisher(session, key)


def on_token_loss(session: zenoh.Session, key: str, callback: Callable[[], object], grace_s: float = 3.0) -> object:
    """Call `callback()` when a liveliness token that was once seen under `key` has been gone for
    `grace_s` (how a vessel or a recorder started by hand notices that the plant is gone). A member
    that was frozen sees every remote token vanish and come back as it reconnects: the grace period
    keeps that from counting. Keep the returned object alive."""
    state = {"seen": False, "present": False, "lost_at": 0.0}

    def check(lost_at: float) -> None:
        if not state["present"] and state["lost_at"] == lost_at:
            callback()

    def on_change(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            state["seen"] = state["present"] = True
        elif state["seen"]:
            state["present"] = False
            state["lost_at"] = t = time.monotonic()
            timer = threading.Timer(grace_s, check, args=(t,))
            timer.daemon = True
            timer.start()

    return session.liveliness().declare_subscriber(key, on_change, history=True)


def fetch_scenario(session: zenoh.Session, key: str, timeout_s: float = 30.0) -> str:
    """The resolved scenario from the run's queryable, retried until it answers or time runs out."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for reply in session.get(key, timeout=2.0):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes().decode()
        time.sleep(0.1)
    raise TimeoutError(f"no reply from {key} within {timeout_s} s (is the plant up and the run name right?)")
