"""The run report, recomputed from a recorded run alone."""

from __future__ import annotations

import json
import sys
from collections.abc import Callable

import msgspec
import numpy as np

from fleet.faults import (
    CommandDelayFault,
    CommandLossFault,
    DisturbanceFault,
    FaultSpec,
    FreezeFault,
    KillFault,
    RecorderKillFault,
    RestartFault,
    fault_step,
)
from fleet.messages import NODE_COUNTS
from fleet.metrics import (
    AXES,
    SETTLED_SHARE,
    SLOT_TOLERANCE,
    by_axis,
    format_table,
    formation_error,
    formation_report,
    run_leader,
    settled_stats,
    ship_summary,
    time_to_slot,
)
from fleet.model import SHIP_MODELS, command_bound, within_command_bound
from fleet.scenario import Scenario
from fleet.sweep import result_row
from logging_tools.mcap_io import RunData
from logging_tools.style import names_models

STATUSES = ("ok", "lost", "rejoined", "no_data")  # a ship's status in the report, with a detail string


def ship_status(data: RunData, ship: int) -> tuple[str, str]:
    """(status, detail): 'ok' (never lost), 'lost' (lost at the end of the log), 'rejoined' (lost and
    back at the end), with what happened when: 'lost at 60.00 s, rejoined at 90.12 s'."""
    parts = []
    status = "ok"
    for e in data.events:
        if e.ship != ship:
            continue
        if e.kind == "member_lost":
            parts.append(f"lost at {e.t:.2f} s")
            status = "lost"
        elif e.kind == "member_rejoined":
            parts.append(f"rejoined at {e.t:.2f} s")
            status = "rejoined"
        elif e.kind == "controller_failed":  # its vessel's plug-in failed; the plant then loses it
            parts.append(f"its controller failed at {e.t:.2f} s")
    return status, ", ".join(parts)


def _fault_end(f: FaultSpec, duration: float, faults: list) -> float:
    """When a fault stops acting: a window's end, a kill's restart (or the end of the run if none),
    the end of the run for a change that stays (thrust limit, disturbance, recorder gone)."""
    if isinstance(f, FreezeFault | CommandLossFault | CommandDelayFault):
        return f.t + f.duration
    if isinstance(f, KillFault):
        return min((g.t for g in faults if isinstance(g, RestartFault) and g.ship == f.ship and g.t > f.t),
                   default=duration)
    if isinstance(f, RestartFault):
        return f.t
    return duration  # thrust limit, disturbance, recorder gone: they stay


def _window_max(t: np.ndarray, err: np.ndarray, lo: float, hi: float) -> float | None:
    sel = (t >= lo - 1e-9) & (t <= hi + 1e-9)
    return float(err[sel].max()) if np.any(sel) else None


# Where the ships of a scenario are at every step of a run of it: eta (steps + 1, ships, 3). The
# report asks this of a run without the other members' faults; the caller provides the engine.
FaultFreeRun = Callable[[Scenario, int], np.ndarray]


def fault_report(data: RunData, errors: dict[int, tuple[np.ndarray, np.ndarray]],
                 fault_free: FaultFreeRun | None = None) -> dict:
    """Per ship: its faults, when it was lost and rejoined, how fast that was noticed, its formation
    error before, during and after; and whether the ships without faults were disturbed."""
    sc = data.scenario
    T = sc.timing.duration
    applied = {(e.detail.get("action"), e.detail.get("index")): e.detail for e in data.events
               if e.kind == "fault_applied" and isinstance(e.detail, dict)}
    out: dict = {"ships": [], "unfaulted": []}
    windows = []
    for sid in sc.ship_ids:
        mine = [(i, f) for i, f in enumerate(sc.faults) if getattr(f, "ship", None) == sid]
        t, err = errors.get(sid, (np.zeros(0), np.zeros(0)))
        if not mine:
            continue
        t0 = min(f.t for _, f in mine)
        t1 = max(_fault_end(f, T, sc.faults) for _, f in mine)
        windows.append((t0, t1))
        lost = [e for e in data.events if e.kind == "member_lost" and e.ship == sid]
        back = [e for e in data.events if e.kind == "member_rejoined" and e.ship == sid]
        stale = [e for e in data.events if e.kind == "stale" and e.ship == sid]
        notice = []
        for i, f in mine:
            action = "kill" if isinstance(f, KillFault) else "freeze" if isinstance(f, FreezeFault) else None
            info = applied.get((action, i))
            if info is None or "wall" not in info:  # (the in-process engine has no wall clock to notice by)
                continue
            after = [e for e in lost if isinstance(e.detail, dict) and e.detail.get("wall", 0) >= info["wall"]]
            if after:
                notice.append({"fault": action, "t": f.t,
                               "lost_after_ms": 1000.0 * (after[0].detail["wall"] - info["wall"])})
        after_t = t[t >= t1] if len(t) else t
        rejoin = None
        if len(after_t):
            ts = time_to_slot(after_t, err[t >= t1])
            rejoin = None if ts is None else ts - t1
        out["ships"].append({
            "ship": sid,
            "faults": [{"kind": f.__struct_config__.tag, **_fields(f)} for _, f in mine],
            "lost_at": [e.t for e in lost], "rejoined_at": [e.t for e in back], "stale_steps": len(stale),
            "noticed": notice,
            "error_before_m": _window_max(t, err, max(0.0, t0 - 5.0), t0 - 1e-6) if len(t) else None,
            "error_during_max_m": _window_max(t, err, t0, t1) if len(t) else None,
            "error_final_m": float(err[-1]) if len(err) else None,
            "back_in_slot_after_s": rejoin,
        })
    glob = [f for f in sc.faults if getattr(f, "ship", None) is None]
    member_windows = list(windows)  # faults of members, not fleet-wide ones (disturbance, recorder)
    out["fleet_wide"] = [{"kind": f.__struct_config__.tag, "t": f.t} for f in glob]
    for f in glob:
        windows.append((f.t, _fault_end(f, T, sc.faults)))
    faulted = {r["ship"] for r in out["ships"]}
    unfaulted = [sid for sid in sc.ship_ids if sid not in faulted and len(errors.get(sid, ((), ()))[0])]
    lockstep = sc.timing.mode == "lockstep"
    # Under strategic path following every member moves with the leader, which slows for the others
    # by design: there a ship is disturbed if it leaves its slot (against the broadcast leader), as
    # in realtime, not if it is elsewhere than in a run without the others.
    if lockstep and windows and unfaulted and fault_free is not None and not sc.path_following:
        # Decentralized and deterministic: an undisturbed ship moves exactly as it would alone
        # (a disturbance change is in its fault-free run too: it is the sea, not another member).
        deviation = deviation_from_fault_free(data, unfaulted, fault_free)
        first = min(a for a, _ in windows)
        for sid in unfaulted:
            out["unfaulted"].append(_unfaulted_entry(sid, errors[sid], first, T, deviation[sid],
                                                     deviation[sid] > DEVIATION_TOLERANCE))
    elif member_windows and unfaulted:
        # Realtime runs are not reproducible: a ship is disturbed if it leaves the slot it had settled
        # in before the first member's fault. A change of the sea moves every ship: with one in the
        # run, that cannot be told apart.
        first = min(a for a, _ in member_windows)
        sea_changed = any(isinstance(f, DisturbanceFault) for f in glob)
        for sid in unfaulted:
            entry = _unfaulted_entry(sid, errors[sid], first, T, None, None)
            if entry["in_slot_before_faults_from_s"] is not None and not sea_changed:
                worst = entry["error_after_first_fault_max_m"]
                entry["disturbed"] = bool(worst is not None and worst > SLOT_TOLERANCE)
            out["unfaulted"].append(entry)
    return out


def _unfaulted_entry(ship: int, series: tuple[np.ndarray, np.ndarray], first: float, last: float,
                     deviation: float | None, disturbed: bool | None) -> dict:
    t, err = series
    before = t < first
    settled = time_to_slot(t[before], err[before]) if np.any(before) else None
    return {"ship": ship, "in_slot_before_faults_from_s": settled,
            "error_after_first_fault_max_m": _window_max(t, err, first, last),
            "deviation_from_fault_free_m": deviation, "disturbed": disturbed}


DEVIATION_TOLERANCE = 1e-9  # m: lockstep runs are bit-for-bit reproducible


def deviation_from_fault_free(data: RunData, ships: list[int], fault_free: FaultFreeRun) -> dict[int, float]:
    """Largest distance of each ship (with recorded states) from where it is, step for step, in a run
    of the same scenario without the faults of other members (the in-process engine, the ships
    alone: with no communication between ships, that is exactly where an undisturbed ship would be)."""
    import msgspec

    sc = data.scenario
    alone = msgspec.structs.replace(sc, ships=[sc.ship(s) for s in ships],
                                    faults=[f for f in sc.faults if isinstance(f, DisturbanceFault)])
    last = max(int(data.ships[s].state_step.max()) for s in ships)
    if last * len(ships) >= 50_000:  # a few seconds or more: say what the wait is
        print(f"report: re-running ship(s) {', '.join(map(str, ships))} alone without the faults, {last} steps, "
              "to tell whether they were disturbed", file=sys.stderr, flush=True)
    ref = fault_free(alone, last)
    out = {}
    for i, sid in enumerate(ships):
        s = data.ships[sid]
        out[sid] = float(np.hypot(*(s.eta[:, :2] - ref[s.state_step, i, :2]).T).max())
    return out


def _fields(f: FaultSpec) -> dict:
    import msgspec

    return {k: v for k, v in msgspec.to_builtins(f).items() if k not in ("kind", "ship")}


def applicable_commands(sc: Scenario, step: np.ndarray, t: np.ndarray, tau: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray]:
    """The recorded commands a plant could have applied (times and thrusts): within the hull's
    physical bound, and the first one to each step (a later one to the same step is stale)."""
    if not len(tau):
        return t, tau
    ok = within_command_bound(tau.T, command_bound(SHIP_MODELS[sc.ships[0].model]))
    step, t, tau = step[ok], t[ok], tau[ok]
    _, first = np.unique(step, return_index=True)
    return t[first], tau[first]


def summarize(data: RunData, fault_free: FaultFreeRun | None = None) -> dict:
    """The run's summary (`fleet report`). In lockstep, with `fault_free` (an engine), whether a
    ship without faults was disturbed is told step by step against a run of it without the others'
    faults; without it, that question is left open (None)."""
    sc = data.scenario
    last = max((int(s.state_step.max()) for s in data.ships.values() if len(s.state_step)), default=0)
    leader, leader_U = run_leader(sc, data.leader, last + 1)
    rows = []
    errors = {}
    for sid in sc.ship_ids:
        s = data.ships.get(sid)
        if s is None:
            rows.append({"ship": sid, "status": "no_data", "status_detail": "no states recorded",
                         "time_to_slot_s": None, "final_formation_error_m": None, "max_formation_error_m": None,
                         "max_abs_tau": by_axis(np.zeros(3)), "max_abs_tau_commanded": by_axis(np.zeros(3)),
                         "thrust_saturated": False})
            continue
        cmd_t, tau = applicable_commands(sc, s.cmd_step, s.cmd_t, s.tau)
        rows.append(ship_summary(sc, sid, s.state_step, s.state_t, s.eta, cmd_t, tau, leader,
                                 *ship_status(data, sid)))
        errors[sid] = (s.state_t, formation_error(sc, sid, s.state_step, s.eta, leader))
    if names_models([sh.model for sh in sc.ships]) or any(sc.controller_name(i) != "guided" for i in sc.ship_ids):
        for row in rows:  # each ship's hull and law, where the fleet has more than Cybership II's
            row["model"], row["controller"] = sc.ship(row["ship"]).model, sc.controller_name(row["ship"])
    out = {"run": data.metadata.get("fleetsim", {}).get("run", data.path.parent.name),
           "scenario": sc.name, "engine": data.metadata.get("fleetsim", {}).get("engine", "?"),
           "mode": data.metadata.get("fleetsim", {}).get("mode", "?"), "steps": last, "ships": rows,
           "messages": sum(data.counts.values()), "undecodable_in_log": sum(data.undecodable.values()),
           "recovered_from_truncated_file": data.recovered,
           "damaged_file": [d._asdict() for d in data.damage], "messages_lost_to_damage": data.messages_lost,
           "file_read_note": data.read_note, "misplaced_in_log": dict(data.misplaced)}
    out["recording"] = {"guidance_every": data.guidance_every}
    if sc.sensors is not None:
        out["sensors"] = msgspec.to_builtins(sc.sensors)
    failed = [e for e in data.events if e.kind == "controller_failed" and isinstance(e.detail, dict)]
    if failed:  # plug-in controllers that stopped their vessels (docs/plugins.md)
        out["controller_failures"] = [{"ship": e.ship, "t": e.t, "step": e.step, "plugin": e.detail.get("plugin"),
                                       "error": e.detail.get("error")} for e in failed]
    # the run's end as the plant said it, after its last step, on the run's own events key (read_run
    # keeps no other), and a file that holds that last step: the clock of every step, nothing damaged
    ended = [e for e in data.events if e.kind == "run_ended" and e.step is not None and e.step >= sc.steps]
    out["file_holds_every_step"] = data.clock_steps >= sc.steps + 1 and not data.damage
    out["completed"] = bool(ended) and out["file_holds_every_step"]
    # the fault event itself may be in the chunk the killed recorder never wrote: the scenario says it
    # (a killed recorder leaves no footer; the log then ends near the kill's time, a lost chunk aside)
    last_t = max((float(s.state_t.max()) for s in data.ships.values() if len(s.state_t)), default=0.0)
    kills = [f.t for f in sc.faults if isinstance(f, RecorderKillFault) and f.t <= last_t + 10.0]
    out["log_cut_by_recorder_kill"] = kills[0] if kills and data.recovered and not out["completed"] else None
    out["formation"] = _formation(data, leader, leader_U, last)
    out["settled"] = settled_report(data, errors)
    out.update(timing_report(data, out["mode"]))
    if sc.faults or any(e.kind in ("member_lost", "stale", "bad_message") for e in data.events):
        out["fault_report"] = fault_report(data, errors, fault_free)
    if ended and isinstance(ended[-1].detail, dict) and "bad_messages" in ended[-1].detail:
        d = ended[-1].detail
        out["bad_messages"] = d["bad_messages"]
        out["bad_events"] = d.get("bad_events", {})
        # what the plant says it published against what the file holds (the run_ended event itself
        # is counted after it is sent, so events are left out)
        out["lost_messages"] = unrecorded(d.get("published", {}), data.counts)
        out["link_faults"] = {"dropped": d.get("dropped_by_fault", {}), "delayed": d.get("delayed_by_fault", {})}
        out["late_answers_dropped"] = d.get("late_answers", 0)
    if any(n.startswith("vessel-") for n in node_counts_of(data)):
        out.update(vessel_counts(data, out["completed"] and out["log_cut_by_recorder_kill"] is None))
    return out


def settled_report(data: RunData, errors: dict[int, tuple[np.ndarray, np.ndarray]]) -> dict:
    """The formation error's statistics over the settled window, the last half of the run (from
    half the last recorded state's time to it): with a moving sea the final error alone says little.
    With a [sea], also how far the law's estimate b_hat is from the force the sea puts on the ship
    (the states' b_env, what b_hat estimates) there, per earth-fixed axis, at each guidance row."""
    last_t = max((float(s.state_t.max()) for s in data.ships.values() if len(s.state_t)), default=0.0)
    start = (1.0 - SETTLED_SHARE) * last_t
    rows = []
    for sid in data.scenario.ship_ids:
        row: dict = {"ship": sid}
        t, err = errors.get(sid, (np.zeros(0), np.zeros(0)))
        row["formation_error_mean_m"], row["formation_error_p95_m"] = settled_stats(t, err, last_t)
        s = data.ships.get(sid)
        gd = s.guidance if s is not None else {}
        if s is not None and s.b_env is not None and "b_hat" in gd and len(s.state_step):
            idx = np.minimum(np.searchsorted(s.state_step, gd["step"]), len(s.state_step) - 1)
            ok = (s.state_step[idx] == gd["step"]) & (gd["t"] >= start)
            b_env, b_hat = s.b_env[idx[ok]], gd["b_hat"][ok]
            err_b = np.abs(b_hat - b_env)
            if len(err_b):
                row["b_hat_error_mean"] = by_axis(err_b.mean(axis=0))
                row["b_hat_error_p95"] = by_axis(np.percentile(err_b, 95.0, axis=0))
                row["b_env_mean"] = by_axis(b_env.mean(axis=0))
                row["b_hat_mean"] = by_axis(b_hat.mean(axis=0))
        rows.append(row)
    return {"from_s": start, "to_s": last_t, "ships": rows}


def node_counts_of(data: RunData) -> dict[str, dict]:
    """What each node counted of its own work, by node, as it said on the bus when it left (an event
    of kind NODE_COUNTS, recorded with the run) and, for the recorder, what it wrote into the file's
    metadata. A node killed with SIGKILL (or ended after the recorder) has none."""
    out: dict[str, dict] = {}
    for e in data.events:
        if e.kind == NODE_COUNTS and isinstance(e.detail, dict) and isinstance(e.detail.get("node"), str):
            out[e.detail["node"]] = e.detail
    rec = data.metadata.get("recorder", {})
    if "counts" in rec:
        try:
            out["recorder"] = {"node": "recorder", "received": json.loads(rec["counts"])}
        except json.JSONDecodeError:
            pass
    return out


def vessel_counts(data: RunData, whole: bool) -> dict:
    """From the vessels' own counts: what they counted and dropped (`vessel_bad_messages`, by
    kind/reason) and, for a run recorded to its end (`whole`), per key, what they say they published
    that the file lacks (`lost_from_vessels`)."""
    published: dict[str, int] = {}
    bad: dict[str, int] = {}
    for node, c in node_counts_of(data).items():
        if not node.startswith("vessel-"):
            continue
        for k, v in (c.get("published") or {}).items():
            published[k] = published.get(k, 0) + v
        for k, v in (c.get("bad_by_reason") or {}).items():
            bad[k] = bad.get(k, 0) + v
    out: dict = {"vessel_bad_messages": bad}
    if whole:
        out["lost_from_vessels"] = unrecorded(published, recorded_counts(data))
    return out


def _formation(data: RunData, leader: np.ndarray, leader_U: np.ndarray | None, last: int) -> dict:
    """The formation-level figures over the steps every ship has a state for (composition error
    needs them all at once)."""
    sc = data.scenario
    ships = {sid: s for sid, s in data.ships.items() if sid in sc.ship_ids and len(s.state_step)}
    common = None
    for s in ships.values():
        st = set(s.state_step.tolist())
        common = st if common is None else common & st
    steps = np.array(sorted(k for k in (common or ()) if 0 <= k <= last), dtype=int)
    pos = {}
    for sid, s in ships.items():
        idx = {k: i for i, k in enumerate(s.state_step.tolist())}
        pos[sid] = s.eta[[idx[k] for k in steps], :2] if len(steps) else np.zeros((0, 2))
    lag = None
    if data.leader and sc.path_following:  # a leader takes part in path following alone (fleet.topics)
        lag = np.array([x.lag for x in data.leader])
    U = leader_U[steps] if leader_U is not None else None
    return formation_report(sc, steps * sc.timing.dt, leader[steps], U, pos, lag, steps, data.events)


def recorded_counts(data: RunData) -> dict[str, int]:
    """Messages per key the recorder took: the file's counts, and for guidance recorded every K > 1
    steps the samples the recorder received (its metadata's counts), of which it wrote every K-th."""
    if data.guidance_every == 1:
        return data.counts
    try:
        taken = json.loads(data.metadata.get("recorder", {}).get("counts", "{}"))
    except ValueError:
        taken = {}
    if not isinstance(taken, dict):
        taken = {}
    return {**data.counts, **{k: v for k, v in taken.items() if isinstance(k, str) and k.endswith("/guidance")
                              and isinstance(v, int)}}


def unrecorded(published: dict[str, int], recorded: dict[str, int]) -> dict[str, int]:
    """Per key, how many of the messages a node says it published the file does not hold. Events
    are left out (the run_ended event counts itself after it is sent); a key the file holds more
    of (someone else published there too) lost nothing."""
    return {k: v - recorded.get(k, 0) for k, v in published.items()
            if not k.endswith("/events") and v > recorded.get(k, 0)}


BEHIND_SHARE = 0.05  # a realtime run with more late steps or stale commands than this did not keep real time


def kept_real_time(late_share: float, stale_share: float) -> bool:
    """Whether a realtime run kept real time: few enough late steps and stale commands (BEHIND_SHARE)."""
    return late_share <= BEHIND_SHARE and stale_share <= BEHIND_SHARE


def timing_report(data: RunData, mode: str | None = None) -> dict:
    """Late steps, stale commands and latency where the run recorded them (stats channel); for a
    realtime run, whether it kept real time (`realtime_kept_up`) and, if not, the one-line warning."""
    if not data.stats:
        return {}
    lat = np.array([x for s in data.stats for x in s.latency_ms], dtype=float)
    late = sum(1 for s in data.stats if s.late)
    stale = sum(len(s.stale) for s in data.stats)
    n = len(data.stats)
    late_answers = sum(1 for s in data.stats for a in s.answered if a < s.step)
    # every live ship owes an answer each step: on time, or stale (late answers count as stale there)
    on_time = sum(len(s.ships) for s in data.stats) - late_answers
    # a frozen member is stale by design from its freeze until it is lost: the fault's, not the machine's
    frozen = frozen_steps(data.scenario)
    stale_frozen = sum(1 for s in data.stats for ship in s.stale if (ship, s.step) in frozen)
    out = {"timing": {"steps_measured": n, "late_steps": late, "late_share": late / n,
                      "stale_commands": stale, "stale_share": stale / max(on_time + stale, 1),
                      "stale_while_frozen": stale_frozen,
                      "late_answers": late_answers,
                      "steps_with_a_member_lost": sum(1 for s in data.stats if s.lost),
                      "steps_with_a_stale_command": sum(1 for s in data.stats if s.stale)}}
    if len(lat):
        out["timing"]["latency_ms"] = {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
                                       "max": float(lat.max())}
    if mode == "realtime":
        t = out["timing"]
        unfaulted = (t["stale_commands"] - stale_frozen) / max(on_time + stale - stale_frozen, 1)
        kept_up = kept_real_time(t["late_share"], unfaulted)
        out["realtime_kept_up"] = kept_up
        sc = data.scenario
        out["realtime_warning"] = None if kept_up else behind_warning(t["late_share"], unfaulted,
                                                                      sc.timing.speed, len(sc.ship_ids))
    return out


def frozen_steps(sc: Scenario) -> set[tuple[int, int]]:
    """(ship, step) of every step from a member's freeze to its thaw, landed as the faults land them."""
    dt = sc.timing.dt
    return {(f.ship, k) for f in sc.faults if isinstance(f, FreezeFault) and f.target != "leader"
            for k in range(fault_step(f.t, dt), fault_step(min(f.t + f.duration, sc.timing.duration), dt))}


def behind_warning(late_share: float, stale_share: float, speed: float, ships: int) -> str:
    """The one line a realtime run that could not keep real time opens its report with."""
    fewer = f", with fewer processes (--vessels-per-process {ships})" if ships > 1 else ""
    return (f"WARNING: this realtime run fell behind real time ({100 * late_share:.1f} % of steps late, "
            f"{100 * stale_share:.1f} % of commands stale): its results show the machine's load, not the law. "
            f"Run it slower (--speed {speed / 2:g}){fewer}, on a quieter machine, or in lockstep (--mode lockstep)")


def format_report(summary: dict) -> str:
    lines = [summary["realtime_warning"]] if summary.get("realtime_warning") else []
    lines += [f"run {summary['run']}  scenario {summary['scenario']}  engine {summary['engine']}  "
              f"mode {summary['mode']}  steps {summary['steps']}", format_table(summary["ships"])]
    every = summary.get("recording", {}).get("guidance_every", 1)
    if every != 1:
        lines.append(f"recording: guidance telemetry every {every} steps (states and commands at every step)")
    if "sensors" in summary:
        lines.append(sensors_line(summary["sensors"]))
    if any("model" in r for r in summary["ships"]):
        lines.append("hulls: " + ", ".join(f"ship {r['ship']} {r['model']} ({r['controller']})"
                                           for r in summary["ships"] if "model" in r))
    for f in summary.get("controller_failures", []):
        lines.append(f"controller failed: at {f['t']:.2f} s {f['error']}; its vessel stopped, the run went on "
                     "without it")
    t = summary.get("timing")
    if t and summary.get("mode") == "realtime":
        line = (f"timing: {t['late_steps']} late steps of {t['steps_measured']} ({100 * t['late_share']:.3f} %), "
                f"{t['stale_commands']} stale commands ({100 * t['stale_share']:.3f} %, "
                f"{t.get('late_answers', 0)} answered late)")
    elif t:  # lockstep records step statistics only while a member is stale or lost
        line = "timing: " + lockstep_timing(t)
    if t:
        if "latency_ms" in t:
            la = t["latency_ms"]
            line += (f", state->command latency (late answers included) p50 {la['p50']:.3f} ms "
                     f"p99 {la['p99']:.3f} ms max {la['max']:.3f} ms")
        lines.append(line)
    fr = summary.get("fault_report")
    if fr and (fr["ships"] or fr.get("fleet_wide")):  # (a fault-free run's losses are in the table and timing)
        fleet_wide = "".join(f" {g['kind']} at {g['t']:g} s (fleet-wide);" for g in fr.get("fleet_wide", []))
        lines.append("faults:" + fleet_wide.rstrip(";"))
        for r in fr["ships"]:
            sid = r["ship"]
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
            settled_before = r["error_before_m"] is not None and r["error_before_m"] <= SLOT_TOLERANCE
            if settled_before and r["error_during_max_m"] is not None and r["error_during_max_m"] <= SLOT_TOLERANCE:
                parts.append("stayed within 0.1 m of its slot throughout")
            elif r["back_in_slot_after_s"] is not None:
                parts.append(f"back within 0.1 m {r['back_in_slot_after_s']:.2f} s after the fault ended")
            lines.append("  " + "; ".join(parts))
        for u in fr["unfaulted"]:
            sid = u["ship"]
            dev = u["deviation_from_fault_free_m"]
            same = ("settled before the first fault" if u["in_slot_before_faults_from_s"] is not None
                    else "not yet settled at the first fault") if dev is None else \
                "moved exactly as in its fault-free run" if dev == 0 else \
                f"at most {dev:.3g} m from where it is in its fault-free run"
            verdict = {True: "DISTURBED", False: "undisturbed", None: "cannot tell (realtime, still assembling)"}
            worst = u["error_after_first_fault_max_m"]
            lines.append(f"  ship {sid} (no fault): {verdict[u['disturbed']]}; {same}"
                         + ("" if worst is None else f"; largest formation error after the first fault {worst:.3g} m"))
    fm = summary.get("formation")
    if fm:
        lines.extend(format_formation(fm))
    lines.extend(format_settled(summary.get("settled")))
    if "lost_messages" in summary:
        lost = summary["lost_messages"]
        lines.append("messages lost between the plant and the recorder: "
                     + (", ".join(f"{k} {v}" for k, v in lost.items()) if lost else "none"))
    if "lost_from_vessels" in summary:
        lost = summary["lost_from_vessels"]
        lines.append("messages lost between the vessels and the recorder: "
                     + (", ".join(f"{k} {v}" for k, v in lost.items()) if lost else "none"))
    for key, who in (("bad_messages", "the plant's commands"), ("bad_events", "the plant's events"),
                     ("vessel_bad_messages", "the vessels"), ("refused_events", "the launcher")):
        bad = summary.get(key)
        if bad and any(bad.values()):
            lines.append(f"bad messages counted and dropped by {who}: "
                         + ", ".join(f"{k} {v}" for k, v in bad.items() if v))
    if summary.get("late_answers_dropped"):
        lines.append(f"answers too late to use (after the step's deadline, or from a member marked lost "
                     f"or to a state sent before its loss), dropped: "
                     f"{summary['late_answers_dropped']}")
    lf = summary.get("link_faults")
    if lf and (lf["dropped"] or lf["delayed"]):
        lines.append(f"link faults: dropped commands {lf['dropped']}, delayed commands {lf['delayed']}")
    if summary.get("undecodable_in_log"):
        lines.append(f"undecodable messages in the log: {summary['undecodable_in_log']}")
    if summary.get("log_cut_by_recorder_kill") is not None:
        lines.append(f"note: the log stops at step {summary['steps']}: the recorder was killed by a recorder_kill "
                     f"fault at {summary['log_cut_by_recorder_kill']:g} s (the table covers what was recorded)")
    elif not summary.get("completed", True):
        lines.append(f"note: the run stopped at step {summary['steps']} before its end (diverged, killed or "
                     "interrupted); the table covers what was recorded")
    if summary.get("recovered_from_truncated_file"):
        lines.append("note: the file had no footer (recorder killed?); this report covers its complete chunks")
    damaged = summary.get("damaged_file")
    if damaged:
        lost = summary.get("messages_lost_to_damage")
        chunks = sum(1 for d in damaged if d["what"] == "chunk")
        lines.append(f"note: the file is damaged: {'an unknown number of' if lost is None else lost} messages lost "
                     f"in {chunks} unreadable chunk(s) (from byte {damaged[0]['offset']}: {damaged[0]['reason']}); "
                     "this report covers every other chunk")
    if summary.get("file_read_note"):
        lines.append(f"note: {summary['file_read_note']}")
    return "\n".join(lines)


def sensors_line(s: dict) -> str:
    """What the vessels measured with (`[sensors]`), in one line."""
    rate = "every step" if s.get("rate_hz") is None else f"{s['rate_hz']:g} Hz"
    between = ", dead-reckoned between samples" if s.get("between") == "dead_reckon" else ""
    own = "; ".join(f"ship {o['id']} " + ", ".join(f"{k.removesuffix('_sigma').replace('_', ' ')} {v:g}"
                                                     for k, v in o.items() if k != "id" and v is not None)
                    for o in s.get("ships", []))
    sig = {k: s.get(k, 0.0) for k in ("position_sigma", "heading_sigma", "velocity_sigma", "yaw_rate_sigma")}
    return (f"sensors: noise sigma position {sig['position_sigma']:g} m, heading {sig['heading_sigma']:g} rad, "
            f"velocity {sig['velocity_sigma']:g} m/s, yaw rate {sig['yaw_rate_sigma']:g} rad/s; "
            f"{rate}{between}; seed {s.get('seed', 0)}" + (f"; own: {own}" if own else ""))


def format_settled(st: dict | None) -> list[str]:
    """The settled window's lines: each ship's formation error (mean, 95th percentile) and, with a
    sea, b_hat's distance from the sea's force per axis."""
    if not st or not st["ships"] or st["to_s"] <= 0.0:
        return []
    lines = [f"settled (the last half, {st['from_s']:.1f}-{st['to_s']:.1f} s):"]
    for r in st["ships"]:
        if r["formation_error_mean_m"] is None:
            continue
        line = (f"  ship {r['ship']}: formation error mean {r['formation_error_mean_m']:.3g} m, "
                f"p95 {r['formation_error_p95_m']:.3g} m")
        if "b_hat_error_mean" in r:
            me, p95 = r["b_hat_error_mean"], r["b_hat_error_p95"]
            line += ("; |b_hat - b_env| mean " + "/".join(f"{me[a]:.3g}" for a in AXES)
                     + ", p95 " + "/".join(f"{p95[a]:.3g}" for a in AXES) + " (N, N, Nm)")
        lines.append(line)
    return lines


def lockstep_timing(t: dict) -> str:
    """A lockstep run's step statistics in words: a lost member owes no command, so its steps are
    told apart from the steps with a stale one (a command the plant went on without)."""
    n, lost = t["steps_measured"], t.get("steps_with_a_member_lost")
    stale = t["stale_commands"]
    stale_words = "no stale commands" if stale == 0 else f"{stale} stale commands (the plant held a ship's last one)"
    if lost is None:  # a summary written before the field existed
        return f"{n} steps with a member stale or lost; {stale_words}"
    with_stale = t.get("steps_with_a_stale_command", 0)
    parts = ([f"a member lost for {lost} steps"] if lost else []) + [stale_words + (
        f" in {with_stale} steps" if stale else "")]
    return "; ".join(parts)


def format_formation(fm: dict) -> list[str]:
    """The formation as a whole, in a few lines: strategy, leader, shape, and the limited members."""
    ce = fm["composition_error_max_last_quarter_m"]
    line = f"formation: {fm['strategy'].replace('_', ' ')}"
    if fm["kappa"] is not None:
        line += (f" (kappa {fm['kappa']:g}); leader speed min {fm['leader_speed_min_m_s']:.3f} m/s, "
                 f"final {fm['leader_speed_final_m_s']:.3f} m/s; schedule lag {fm['schedule_lag_final_m']:.2f} m")
        if fm["lag_final"] is not None:
            line += f"; weakest link's lag {fm['lag_final']:.3g} (max {fm['lag_max']:.3g})"
    if ce is not None:
        line += (f"; composition error final {fm['composition_error_final_m']:.3g} m, "
                 f"max over the last quarter {ce:.3g} m")
    out = [line]
    for v in fm["limited_members"]:
        sid = v["ship"]
        lim = ", ".join(f"{x:g}" for x in v["limit"])
        pf = fm["kappa"] is not None
        need = (f"the {v['needs_m_s']:.3f} m/s the leader may slow to ((1 - kappa) U_1)" if pf
                else f"U_1 = {v['needs_m_s']:.3f} m/s, which the leader keeps")
        what = ("can make " if v["can_keep_up"] else "cannot make ") + need
        tail = ("" if v["can_keep_up"] else
                ": it falls out of formation" + (" in both strategies" if pf else ""))
        out.append(f"  ship {sid} thrust-limited to [{lim}]: at most {v['speed_at_most_m_s']:.3f} m/s on this run's "
                   f"headings; {what}{tail}")
    return out


def recorded_row(data: RunData) -> dict:
    """A sweep's row (`fleet.sweep.result_row`) recomputed from a recorded run: over the steps every
    ship has a state for, with the commands a plant could have applied, the run's events and the
    leader's broadcasts. A run recorded by a sweep (`--record`) gives back its row."""
    sc = data.scenario
    ships = {sid: data.ships[sid] for sid in sc.ship_ids if sid in data.ships}
    common: set[int] | None = None
    for s in ships.values():
        common = set(s.state_step.tolist()) if common is None else common & set(s.state_step.tolist())
    steps = np.array(sorted(common or ()), dtype=int) if len(ships) == len(sc.ship_ids) else np.zeros(0, int)
    eta, thrust = {}, {}
    for sid, s in ships.items():
        idx = {k: i for i, k in enumerate(s.state_step.tolist())}
        eta[sid] = s.eta[[idx[k] for k in steps]] if len(steps) else np.zeros((0, 3))
        thrust[sid] = applicable_commands(sc, s.cmd_step, s.cmd_t, s.tau)
    return result_row(sc, steps, eta, thrust, data.events, data.leader)
