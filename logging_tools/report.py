"""The run report, recomputed from a recorded run alone."""

from __future__ import annotations

import numpy as np

from fleet.metrics import SLOT_TOLERANCE, format_table, formation_error, leader_track, ship_summary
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


def _fault_end(f, duration: float) -> float:
    kind = type(f).__name__
    if kind in ("FreezeFault", "CommandLossFault", "CommandDelayFault"):
        return f.t + f.duration
    if kind in ("ThrustLimitFault", "DisturbanceFault", "RecorderKillFault"):
        return duration
    return f.t


def _window_max(t: np.ndarray, err: np.ndarray, lo: float, hi: float) -> float | None:
    sel = (t >= lo - 1e-9) & (t <= hi + 1e-9)
    return float(err[sel].max()) if np.any(sel) else None


def fault_report(data: RunData, errors: dict[int, tuple[np.ndarray, np.ndarray]]) -> dict:
    """Per ship: its faults, when it was lost and rejoined, how fast that was noticed, its formation
    error before, during and after; and whether the ships without faults were disturbed."""
    sc = data.scenario
    T = sc.timing.duration
    applied = {(e.detail.get("action"), e.detail.get("index")): e.detail for e in data.events
               if e.kind == "fault_applied" and isinstance(e.detail, dict)}
    out: dict = {"ships": {}, "unfaulted": {}}
    windows = []
    for sid in sc.ship_ids:
        mine = [(i, f) for i, f in enumerate(sc.faults) if getattr(f, "ship", None) == sid]
        t, err = errors.get(sid, (np.zeros(0), np.zeros(0)))
        if not mine:
            continue
        t0 = min(f.t for _, f in mine)
        t1 = max(_fault_end(f, T) for _, f in mine)
        restart = [f.t for _, f in mine if type(f).__name__ == "RestartFault"]
        t1 = max([t1] + restart)
        windows.append((t0, t1))
        lost = [e for e in data.events if e.kind == "member_lost" and e.ship == sid]
        back = [e for e in data.events if e.kind == "member_rejoined" and e.ship == sid]
        stale = [e for e in data.events if e.kind == "stale" and e.ship == sid]
        notice = []
        for i, f in mine:
            kind = type(f).__name__
            action = {"KillFault": "kill", "FreezeFault": "freeze"}.get(kind)
            info = applied.get((action, i))
            if info is None:
                continue
            after = [e for e in lost if isinstance(e.detail, dict) and e.detail.get("wall", 0) >= info["wall"]]
            if after:
                notice.append({"fault": action, "t": f.t,
                               "lost_after_ms": 1000.0 * (after[0].detail["wall"] - info["wall"])})
        after_t = t[t >= t1] if len(t) else t
        rejoin = None
        if len(after_t):
            from fleet.metrics import time_to_slot

            ts = time_to_slot(after_t, err[t >= t1])
            rejoin = None if ts is None else ts - t1
        out["ships"][sid] = {
            "faults": [{"kind": f.__struct_config__.tag, **_fields(f)} for _, f in mine],
            "lost_at": [e.t for e in lost], "rejoined_at": [e.t for e in back], "stale_steps": len(stale),
            "noticed": notice,
            "error_before_m": _window_max(t, err, max(0.0, t0 - 5.0), t0 - 1e-6) if len(t) else None,
            "error_during_max_m": _window_max(t, err, t0, t1) if len(t) else None,
            "error_final_m": float(err[-1]) if len(err) else None,
            "back_in_slot_after_s": rejoin,
        }
    glob = [f for f in sc.faults if getattr(f, "ship", None) is None]
    for f in glob:
        windows.append((f.t, _fault_end(f, T)))
    if windows:
        # A ship without faults is disturbed if, once in its slot (0.1 m), it leaves it again while
        # another member is faulted; before it first reaches its slot it is still assembling.
        for sid in sc.ship_ids:
            if sid in out["ships"] or sid not in errors:
                continue
            t, err = errors[sid]
            inside = np.nonzero(err <= SLOT_TOLERANCE)[0]
            t_in = float(t[inside[0]]) if len(inside) else None
            during = [_window_max(t, err, max(a, t_in), b) for a, b in windows if t_in is not None and b >= t_in]
            worst = max((d for d in during if d is not None), default=None)
            out["unfaulted"][sid] = {"in_slot_from_s": t_in, "error_during_max_m": worst,
                                     "disturbed": bool(worst is not None and worst > SLOT_TOLERANCE)}
    return out


def _fields(f) -> dict:
    import msgspec

    return {k: v for k, v in msgspec.to_builtins(f).items() if k not in ("kind", "ship")}


def summarize(data: RunData) -> dict:
    sc = data.scenario
    last = max((int(s.state_step.max()) for s in data.ships.values() if len(s.state_step)), default=0)
    leader = leader_track(sc, last + 1)
    rows = []
    errors = {}
    for sid in sc.ship_ids:
        s = data.ships.get(sid)
        if s is None:
            rows.append({"ship": sid, "time_to_slot_s": None, "final_formation_error_m": float("nan"),
                         "max_formation_error_m": float("nan"), "max_abs_tau": [0.0, 0.0, 0.0],
                         "status": "no data"})
            continue
        rows.append(ship_summary(sc, sid, s.state_step, s.state_t, s.eta, s.tau, leader, ship_status(data, sid)))
        errors[sid] = (s.state_t, formation_error(sc, sid, s.state_step, s.eta, leader))
    out = {"run": data.metadata.get("fleetsim", {}).get("run", data.path.parent.name),
           "scenario": sc.name, "engine": data.metadata.get("fleetsim", {}).get("engine", "?"),
           "mode": data.metadata.get("fleetsim", {}).get("mode", "?"), "steps": last, "ships": rows,
           "messages": sum(data.counts.values()), "undecodable": sum(data.undecodable.values()),
           "recovered_from_truncated_file": data.recovered}
    out.update(timing_report(data))
    if sc.faults or any(e.kind in ("member_lost", "stale", "bad_message") for e in data.events):
        out["fault_report"] = fault_report(data, errors)
    ended = [e for e in data.events if e.kind == "run_ended" and isinstance(e.detail, dict)]
    if ended and "bad_messages" in ended[-1].detail:
        d = ended[-1].detail
        out["bad_messages"] = d["bad_messages"]
        # what the plant says it published against what the file holds (the run_ended event itself
        # is counted after it is sent, so events are left out)
        pub = {k: v for k, v in d.get("published", {}).items() if not k.endswith("/events")}
        out["lost_messages"] = {k: v - data.counts.get(k, 0) for k, v in pub.items() if v != data.counts.get(k, 0)}
        out["link_faults"] = {"dropped": d.get("dropped_by_fault", {}), "delayed": d.get("delayed_by_fault", {})}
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
    if t and summary.get("mode") == "realtime":
        line = (f"timing: {t['late_steps']} late steps of {t['steps_measured']} ({100 * t['late_share']:.3f} %), "
                f"{t['stale_commands']} stale commands ({100 * t['stale_share']:.3f} %)")
    elif t:  # lockstep records step statistics only while a member is stale or lost
        line = (f"timing: {t['stale_commands']} stale commands over {t['steps_measured']} steps "
                "with a member stale or lost")
    if t:
        if "latency_ms" in t:
            la = t["latency_ms"]
            line += f", state->command latency p50 {la['p50']:.3f} ms p99 {la['p99']:.3f} ms max {la['max']:.3f} ms"
        lines.append(line)
    fr = summary.get("fault_report")
    if fr:
        lines.append("faults:")
        for sid, r in fr["ships"].items():
            kinds = ", ".join(f"{f['kind']} at {f['t']:g} s" for f in r["faults"])
            parts = [f"ship {sid}: {kinds}"]
            if r["lost_at"]:
                parts.append("lost at " + ", ".join(f"{t:.2f}" for t in r["lost_at"]) + " s")
            if r["rejoined_at"]:
                parts.append("rejoined at " + ", ".join(f"{t:.2f}" for t in r["rejoined_at"]) + " s")
            for n in r["noticed"]:
                parts.append(f"{n['fault']} noticed after {n['lost_after_ms']:.0f} ms (wall)")
            if r["stale_steps"]:
                parts.append(f"{r['stale_steps']} stale steps")
            err = [f"{name} {v:.3g} m" for name, v in (("before", r["error_before_m"]),
                                                        ("during (max)", r["error_during_max_m"]),
                                                        ("final", r["error_final_m"])) if v is not None]
            parts.append("formation error " + ", ".join(err))
            if r["back_in_slot_after_s"] is not None:
                parts.append(f"back within 0.1 m {r['back_in_slot_after_s']:.2f} s after the fault ended")
            lines.append("  " + "; ".join(parts))
        for sid, u in fr["unfaulted"].items():
            if u["in_slot_from_s"] is None:
                lines.append(f"  ship {sid} (no fault): never reached its slot")
                continue
            verdict = "DISTURBED (left its slot)" if u["disturbed"] else "undisturbed"
            worst = "-" if u["error_during_max_m"] is None else f"{u['error_during_max_m']:.3g} m"
            lines.append(f"  ship {sid} (no fault): {verdict}; in its slot from {u['in_slot_from_s']:.2f} s, "
                         f"largest formation error during faults after that {worst}")
    if "lost_messages" in summary:
        lost = summary["lost_messages"]
        lines.append("messages lost between the plant and the recorder: "
                     + (", ".join(f"{k} {v}" for k, v in lost.items()) if lost else "none"))
    bad = summary.get("bad_messages")
    if bad and any(bad.values()):
        lines.append("bad messages counted and dropped by the plant: "
                     + ", ".join(f"{k} {v}" for k, v in bad.items() if v))
    lf = summary.get("link_faults")
    if lf and (lf["dropped"] or lf["delayed"]):
        lines.append(f"link faults: dropped commands {lf['dropped']}, delayed commands {lf['delayed']}")
    if summary.get("undecodable"):
        lines.append(f"undecodable messages in the log: {summary['undecodable']}")
    if summary.get("recovered_from_truncated_file"):
        lines.append("note: the file had no footer (recorder killed?); this report covers its complete chunks")
    return "\n".join(lines)
