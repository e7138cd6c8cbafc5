"""`fleet plant|vessel|record`: one node, for running a fleet over several hosts."""

from __future__ import annotations

import argparse


def run_hub(a: argparse.Namespace) -> int:
    """A Zenoh router for a fleet spread over several hosts (what `fleet run` hosts itself)."""
    import time

    from launch.zsession import install_signal_handlers, open_hub

    install_signal_handlers()
    session = open_hub(a.listen)
    print(f"hub: listening on {a.listen}", flush=True)
    try:
        while True:
            time.sleep(3600)
    finally:
        session.close()


def add_node_parsers(sub: argparse._SubParsersAction) -> None:
    from fleet import node as vessel
    from logging_tools import recorder
    from plant import node as plant

    for name, mod, help_ in (("plant", plant, "the plant node (integrates every ship)"),
                             ("vessel", vessel, "a vessel controller node"),
                             ("record", recorder, "the MCAP recorder node")):
        p = sub.add_parser(name, help=help_)
        mod.add_arguments(p)
        p.set_defaults(func=mod.run_from_args)
    h = sub.add_parser("hub", help="a Zenoh router for nodes on several hosts")
    h.add_argument("--listen", default="tcp/0.0.0.0:7447", help="endpoint to listen on (default tcp/0.0.0.0:7447)")
    h.set_defaults(func=run_hub)
