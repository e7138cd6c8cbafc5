"""What a plug-in controller costs a vessel per step, side by side in one run, in-process: a vessel's
whole answer along the closed loop (the guided law alone, against the law run alongside for the
guidance plus examples/pd_controller.py's SlotPD and its checks). No target: a plug-in's own cost is
the user's; this says what fleetsim adds around it.

    .venv/bin/python bench/bench_plugins.py
"""

from __future__ import annotations

import msgspec
from bench_underactuated import loop_cost
from common import ROOT, report

from fleet.scenario_toml import load_scenario


def main() -> None:
    guided, _ = load_scenario(ROOT / "scenarios" / "line.toml")
    spec = f"{ROOT / 'examples' / 'pd_controller.py'}:SlotPD"
    plugged = msgspec.structs.replace(guided, ships=[msgspec.structs.replace(s, controller=spec)
                                                     for s in guided.ships])
    steps = 3000
    l_guided = min(loop_cost(guided, steps) for _ in range(3))
    l_plugged = min(loop_cost(plugged, steps) for _ in range(3))
    report("a plug-in controller's vessel answer vs the guided law's, per vessel step (best of 3)", [
        ("vessel answer in the loop, guided law", f"{l_guided * 1e6:8.1f} us"),
        ("vessel answer in the loop, SlotPD plug-in", f"{l_plugged * 1e6:8.1f} us"),
        ("ratio", f"{l_plugged / l_guided:8.2f}x"),
    ])


if __name__ == "__main__":
    main()
