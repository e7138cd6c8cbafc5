"""The run report, recomputed from a recorded run alone."""

from __future__ import annotations

import numpy as np

from fleet.metrics import format_table, leader_track, ship_summary
from logging_tools.mcap_io import RunData


def ship_status(data: RunData, ship: int) -> str:
    """ok, or what happened to the ship: 'lost at 60.00 s, rejoined at 90.12 s'."""
    parts = []
    for e in data.events:
        if e.ship != ship:
            continue
        if e.kind == "member_lost":
            parts.append(f"lost at {e.t:.2f} s")
        elif e.kind == "member_rejoined":
            parts.append(f"rejoined at {e.t:.2f} s")
    return ", ".join(parts) if parts else "ok"


def summarize(data: RunData) -> dict:
    sc = data.scenario
    last = max((int(s.state_step.max()) for s in data.ships.values() if len(s.state_step)), default=0)
    leader = leader_track(sc, last + 1)
    rows = []
    for sid in sc.ship_ids:
        s = data.ships.get(sid)
        if s is None:
            rows.append({"ship": sid, "time_to_slot_s": None, "final_formation_error_m": float("nan"),
                         "max_formation_error_m": float("nan"), "max_abs_tau": [0.0, 0.0, 0.0],
                         "status": "no data"})
            continue
        rows.append(ship_summary(sc, sid, s.state_step, s.state_t, s.eta, s.tau, leader, ship_status(data, sid)))
    out = {"run": data.metadata.get("fleetsim", {}).get("run", data.path.parent.name),
           "scenario": sc.name, "engine": data.metadata.get("fleetsim", {}).get("engine", "?"),
           "mode": data.metadata.get("fleetsim", {}).get("mode", "?"), "steps": last, "ships": rows,
           "messages": sum(data.counts.values()), "undecodable": sum(data.undecodable.values()),
           "recovered_from_truncated_file": data.recovered}
    out.update(timing_report(data))
    return out


def timing_report(data: RunData) -> dict:
    """Late steps, stale commands and latency where the run recorded them (stats channel)."""
    if not data.stats:
        return {}
    lat = np.array([x for s in data.stats for x in s.latency_ms], dtype=float)
    late = sum(1 for s in data.stats if s.late)
    stale = sum(len(s.stale) for s in data.stats)
    n = len(data.stats)
    cells = sum(len(s.ships) for s in data.stats)
    out = {"timing": {"steps_measured": n, "late_steps": late, "late_share": late / n,
                      "stale_commands": stale, "stale_share": stale / max(cells, 1)}}
    if len(lat):
        out["timing"]["latency_ms"] = {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
                                       "max": float(lat.max())}
    return out


def format_report(summary: dict) -> str:
    lines = [f"run {summary['run']}  scenario {summary['scenario']}  engine {summary['engine']}  "
             f"mode {summary['mode']}  steps {summary['steps']}", format_table(summary["ships"])]
    t = summary.get("timing")
    if t:
        line = (f"timing: {t['late_steps']} late steps of {t['steps_measured']} ({100 * t['late_share']:.3f} %), "
                f"{t['stale_commands']} stale commands ({100 * t['stale_share']:.3f} %)")
        if "latency_ms" in t:
            la = t["latency_ms"]
            line += f", state->command latency p50 {la['p50']:.3f} ms p99 {la['p99']:.3f} ms max {la['max']:.3f} ms"
        lines.append(line)
    if summary.get("undecodable"):
        lines.append(f"undecodable messages in the log: {summary['undecodable']}")
    if summary.get("recovered_from_truncated_file"):
        lines.append("note: the file had no footer (recorder killed?); this report covers its complete chunks")
    return "\n".join(lines)
