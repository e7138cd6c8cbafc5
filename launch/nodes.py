"""`fleet plant|vessel|record`: one node, for running a fleet over several hosts."""

from __future__ import annotations

import argparse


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
