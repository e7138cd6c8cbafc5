"""`fleet plant|vessel|record`: one node, for running a fleet over several hosts.

Also where a node started by `fleet run` ties its life to the launcher's (`die_with_launcher`): the
launcher cannot set the parent-death signal in the child between fork and exec (`preexec_fn` is
unsafe in a process with threads, and the launcher hosts the Zenoh router's), so the child sets it
on itself, first thing, from what the launcher put in its environment.
"""

from __future__ import annotations

import argparse
import ctypes
import os
import signal
import sys
from typing import NoReturn

PARENT_PID_ENV = "FLEET_PARENT_PID"  # the launcher's pid, set by the launcher in each child's environment
DEATH_SIGNAL_ENV = "FLEET_DEATH_SIGNAL"  # the signal the child wants when the launcher dies (name or number)
PR_SET_PDEATHSIG = 1
EXIT_PARENT_GONE = 1


def _death_signal(value: str) -> signal.Signals:
    try:
        return signal.Signals(int(value))
    except ValueError:
        pass
    try:
        return signal.Signals[value if value.startswith("SIG") else "SIG" + value]
    except KeyError:
        raise ValueError(f"{DEATH_SIGNAL_ENV}={value!r} is not a signal name or number") from None


def _leave(code: int, message: str) -> NoReturn:
    print(message, file=sys.stderr, flush=True)
    os._exit(code)


def die_with_launcher() -> None:
    """If the launcher asked for it ($FLEET_PARENT_PID), get $FLEET_DEATH_SIGNAL (SIGKILL by default)
    when the parent dies, and leave at once if it is already gone.

    The order closes the race: a launcher that dies before the prctl call has already reparented this
    process, so getppid() no longer names it; one that dies after it sends the signal. Runs once (the
    variables are taken out of the environment, so nothing this node starts inherits them) and does
    nothing when they are unset (a node started by hand). A node that cannot arrange this leaves with
    exit code 2 rather than risk outliving its launcher."""
    want = os.environ.pop(PARENT_PID_ENV, None)
    sig_text = os.environ.pop(DEATH_SIGNAL_ENV, "SIGKILL")
    if want is None:
        return
    try:
        parent = int(want)
    except ValueError:
        _leave(2, f"error: {PARENT_PID_ENV}={want!r} is not a process id")
    try:
        sig = _death_signal(sig_text)
    except ValueError as exc:
        _leave(2, f"error: {exc}")
    prctl = getattr(ctypes.CDLL(None, use_errno=True), "prctl", None)  # Linux only
    if prctl is not None and prctl(PR_SET_PDEATHSIG, ctypes.c_ulong(sig)) != 0:
        err = ctypes.get_errno()
        _leave(2, f"error: prctl(PR_SET_PDEATHSIG, {sig.name}) failed: {os.strerror(err)}")
    if os.getppid() != parent:
        _leave(EXIT_PARENT_GONE, f"error: the launcher (pid {parent}) is gone (parent now pid {os.getppid()}); "
                                 "leaving")


def run_hub(a: argparse.Namespace) -> int:
    """A Zenoh router for a fleet spread over several hosts (what `fleet run` hosts itself)."""
    import time

    from launch.security import hub_security
    from launch.zsession import install_signal_handlers, open_hub

    install_signal_handlers()
    auth, cert, key = hub_security(a)
    session = open_hub(a.listen, auth=auth, tls_cert=cert, tls_key=key)
    print(f"hub: listening on {a.listen}", flush=True)
    try:
        while True:
            time.sleep(3600)
    finally:
        session.close()


def add_node_parsers(sub: argparse._SubParsersAction) -> None:
    # The earliest point a node started by the launcher reaches in this package: before the node
    # modules (numpy, the numerics) are imported. A no-op in any other process.
    die_with_launcher()
    from launch import leader_node
    from launch import plant_node as plant
    from launch import recorder_node as recorder
    from launch import vessel_node as vessel

    for name, mod, help_ in (("plant", plant, "the plant node (integrates every ship)"),
                             ("vessel", vessel, "a vessel controller node"),
                             ("record", recorder, "the MCAP recorder node"),
                             ("leader", leader_node, "the formation leader node (strategic path following)")):
        p = sub.add_parser(name, help=help_)
        mod.add_arguments(p)
        p.set_defaults(func=mod.run_from_args)
    h = sub.add_parser("hub", help="a Zenoh router for nodes on several hosts")
    h.add_argument("--listen", default="tcp/0.0.0.0:7447", help="endpoint to listen on (default tcp/0.0.0.0:7447)")
    h.add_argument("--auth", default=None, metavar="DIR",
                   help="admit only the users in DIR (made there with --run and --vessels if DIR does not exist) "
                        "and enforce the run's access rules; without it (the default) the hub is open to anyone who "
                        "reaches it")
    h.add_argument("--run", default=None, help="with --auth: the run the credentials are made for (default: none)")
    h.add_argument("--vessels", nargs="+", default=None, metavar="IDS",
                   help="with --auth: one vessel user per process, e.g. `--vessels 1 2,3` (default: none)")
    h.add_argument("--tls-cert", default=None, metavar="FILE",
                   help="the hub's TLS certificate (tls/ endpoints; default: none, or --make-tls's)")
    h.add_argument("--tls-key", default=None, metavar="FILE",
                   help="the hub's TLS private key (default: none, or --make-tls's)")
    h.add_argument("--make-tls", default=None, metavar="DIR",
                   help="make a CA (DIR/ca.pem, for the nodes' --tls-ca) and a hub certificate for --tls-name "
                        "(default: none)")
    h.add_argument("--tls-name", action="append", default=None, metavar="HOST",
                   help="an address or DNS name the nodes reach the hub by (repeat for several; default: none)")
    h.set_defaults(func=run_hub)
