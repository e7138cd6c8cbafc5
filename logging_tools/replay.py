"""Replay a recorded run in Rerun: the ships on the map and the guided law's errors over time.

Everything is sent columnar (whole series per entity, `send_columns`), on two timelines: simulation
time `sim_time` and plant `step`. The formation error is recomputed from the recorded states and the
scenario alone; the other series are the vessels' telemetry. Map coordinates: Rerun's 2D view has y
pointing down, so a NED point (north, east) is drawn at (east, -north): north up, east right.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np

from fleet.metrics import formation_error, leader_track
from fleet.paths import path_angle
from logging_tools.mcap_io import RunData, read_run

APP_ID = "fleetsim"
PALETTE = [(230, 60, 60), (40, 120, 230), (40, 170, 80), (240, 160, 20), (150, 80, 200), (20, 180, 190),
           (200, 90, 150), (120, 120, 120), (160, 120, 40), (90, 60, 30)]
HULL = np.array([[0.63, 0.0], [0.35, 0.145], [-0.63, 0.145], [-0.63, -0.145], [0.35, -0.145], [0.63, 0.0]])
MAP_RATE_HZ = 10.0  # map layers are sent at this rate; the time series at every step
TRAIL_S, TRAIL_POINTS = 20.0, 40


def colour(i: int) -> tuple[int, int, int]:
    return PALETTE[i % len(PALETTE)]


def to_map(north, east) -> np.ndarray:
    return np.stack([np.asarray(east, dtype=float), -np.asarray(north, dtype=float)], axis=-1)


def _time_cols(rr, t: np.ndarray, step: np.ndarray) -> list:
    ns = np.round(np.asarray(t) * 1e9).astype(np.int64).astype("timedelta64[ns]")
    return [rr.TimeColumn("sim_time", duration=ns), rr.TimeColumn("step", sequence=np.asarray(step, dtype=np.int64))]


def blueprint():
    import rerun.blueprint as rrb

    series = [
        ("Formation error |R(chi_1)^T (p - p_1) - eps_f| [m]", "/errors/formation"),
        ("Along-track s~ and cross-track e~ [m]", "/errors/along_cross"),
        ("Synchronization omega~", "/errors/omega_tilde"),
        ("Heading error z_psi [rad]", "/errors/z_psi"),
        ("|z_nu|", "/errors/z_nu_norm"),
        ("log10 V_g (control-loop CLF (7))", "/errors/log10_V_g"),
        ("Disturbance estimate b_hat and true b", "/estimate/b"),
        ("Thrust tau [N, N, Nm]", "/thrust"),
    ]
    views = [rrb.TimeSeriesView(origin=o, name=n) for n, o in series]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(rrb.Spatial2DView(origin="/map", name="Map (north up, east right)"),
                         rrb.TextLogView(origin="/events", name="Events"), row_shares=[4, 1]),
            rrb.Tabs(*views[:6], name="Errors"),
            rrb.Tabs(*views[6:], name="Estimate and thrust"),
            column_shares=[3, 2, 2]),
        rrb.TimePanel(timeline="sim_time"),
        collapse_panels=True)


def hull_world(eta: np.ndarray) -> np.ndarray:
    """(N, 6, 2) map coordinates of each row's hull outline."""
    c, s = np.cos(eta[:, 2])[:, None], np.sin(eta[:, 2])[:, None]
    bx, by = HULL[:, 0][None, :], HULL[:, 1][None, :]
    north = eta[:, 0:1] + c * bx - s * by
    east = eta[:, 1:2] + s * bx + c * by
    return to_map(north, east).astype(np.float32)


def log_run(rec, data: RunData) -> dict[str, int]:
    """Send the whole run to a recording stream; returns rows sent per entity (for progress/tests)."""
    import rerun as rr

    sc = data.scenario
    path = sc.build_path()
    dt = sc.timing.dt
    sent: dict[str, int] = {}

    def send(entity: str, t, step, columns) -> None:
        rec.send_columns(entity, indexes=_time_cols(rr, t, step), columns=columns)
        sent[entity] = len(step)

    last = max((int(s.state_step.max()) for s in data.ships.values() if len(s.state_step)), default=0)
    leader = leader_track(sc, last + 1)
    # The path over everything the leader and the collaborators visited.
    ws = [leader]
    for s in data.ships.values():
        if "varpi_c" in s.guidance:
            ws.append(s.guidance["varpi_c"])
    lo, hi = min(float(w.min()) for w in ws) - 5.0, max(float(w.max()) for w in ws) + 5.0
    wgrid = np.linspace(lo, hi, 2000)
    jp = path.jet(wgrid)
    rec.log("/map/path", rr.LineStrips2D([to_map(jp.x, jp.y)], colors=[(150, 150, 150)], radii=0.05), static=True)
    # The virtual leader.
    every = max(1, int(round(1.0 / (MAP_RATE_HZ * dt))))
    lsteps = np.arange(0, last + 1, every)
    jl = path.jet(leader[lsteps])
    send("/map/leader", lsteps * dt, lsteps,
         rr.Points2D.columns(positions=to_map(jl.x, jl.y), radii=np.full(len(lsteps), 0.25),
                                                                   colors=np.tile([0, 0, 0], (len(lsteps), 1))))
    chi_1 = path_angle(path.jet(leader)).chi
    b_true_row = sc.b()
    for i, sid in enumerate(sc.ship_ids):
        s = data.ships.get(sid)
        if s is None or len(s.state_step) == 0:
            continue
        col = colour(i)
        name = f"ship{sid}"
        steps, t, eta = s.state_step, s.state_t, s.eta
        err = formation_error(sc, sid, steps, eta, leader)
        # Static styling: one colour per ship everywhere.
        for ent in ("/errors/formation", "/errors/omega_tilde", "/errors/z_psi", "/errors/z_nu_norm",
                    "/errors/log10_V_g"):
            rec.log(f"{ent}/{name}", rr.SeriesLines(colors=[col], names=[name]), static=True)
        rec.log(f"/errors/along_cross/{name}", rr.SeriesLines(colors=[col, tuple(c // 2 for c in col)],
                                                              names=[f"{name} s~", f"{name} e~"]), static=True)
        send(f"/errors/formation/{name}", t, steps, rr.Scalars.columns(scalars=err))
        # Map: trajectory, hull, slot, collaborator, mediator, desired velocity (at MAP_RATE_HZ).
        rec.log(f"/map/{name}/track", rr.LineStrips2D([to_map(eta[:, 0], eta[:, 1])], colors=[col + (90,)],
                                                      radii=0.02), static=True)
        m_idx = np.arange(0, len(steps), every)
        ms, mt = steps[m_idx], t[m_idx]
        send(f"/map/{name}/hull", mt, ms, rr.LineStrips2D.columns(strips=hull_world(eta[m_idx]),
                                                                  colors=np.tile(col, (len(m_idx), 1))))
        send(f"/map/{name}/position", mt, ms, rr.Points2D.columns(positions=to_map(eta[m_idx, 0], eta[m_idx, 1]),
                                                                  colors=np.tile(col, (len(m_idx), 1)),
                                                                  radii=np.full(len(m_idx), 0.08)))
        gap = max(1, int(round(TRAIL_S / TRAIL_POINTS / dt)))
        back = np.clip(m_idx[:, None] - gap * np.arange(TRAIL_POINTS)[None, ::-1], 0, None)
        trail = to_map(eta[back, 0], eta[back, 1]).astype(np.float32)
        send(f"/map/{name}/trail", mt, ms, rr.LineStrips2D.columns(strips=trail, colors=np.tile(col, (len(m_idx), 1))))
        slot = np.array(sc.ship(sid).slot)
        jl_s = path.jet(leader[ms])
        c1, s1 = np.cos(chi_1[ms]), np.sin(chi_1[ms])
        slot_n = jl_s.x + c1 * slot[0] - s1 * slot[1]
        slot_e = jl_s.y + s1 * slot[0] + c1 * slot[1]
        send(f"/map/{name}/slot", mt, ms, rr.Points2D.columns(positions=to_map(slot_n, slot_e),
                                                              colors=np.tile(col, (len(m_idx), 1)),
                                                              radii=np.full(len(m_idx), 0.15)))
        gd = s.guidance
        if gd:
            gsteps, gt = gd["step"], gd["t"]
            send(f"/errors/along_cross/{name}", gt, gsteps,
                 rr.Scalars.columns(scalars=np.column_stack([gd["s_tilde"], gd["e_tilde"]])))
            send(f"/errors/omega_tilde/{name}", gt, gsteps, rr.Scalars.columns(scalars=gd["omega_tilde"]))
            send(f"/errors/z_psi/{name}", gt, gsteps, rr.Scalars.columns(scalars=gd["z_psi"]))
            send(f"/errors/z_nu_norm/{name}", gt, gsteps,
                 rr.Scalars.columns(scalars=np.linalg.norm(gd["z_nu"], axis=1)))
            send(f"/errors/log10_V_g/{name}", gt, gsteps,
                 rr.Scalars.columns(scalars=np.log10(np.maximum(gd["V_g"], 1e-300))))
            rec.log(f"/estimate/b/{name}", rr.SeriesLines(colors=[col] * 3 + [(0, 0, 0)] * 3,
                                                          names=[f"{name} b_hat_{a}" for a in "xyN"]
                                                          + [f"b_{a} (true)" for a in "xyN"]), static=True)
            b_true = _true_b(data, gt, b_true_row)
            send(f"/estimate/b/{name}", gt, gsteps, rr.Scalars.columns(scalars=np.column_stack([gd["b_hat"], b_true])))
            gi = np.arange(0, len(gsteps), every)
            jc = path.jet(gd["varpi_c"][gi])
            send(f"/map/{name}/collaborator", gt[gi], gsteps[gi],
                 rr.Points2D.columns(positions=to_map(jc.x, jc.y), colors=np.tile((0, 160, 0), (len(gi), 1)),
                                     radii=np.full(len(gi), 0.1)))
            # mediator p_m = p - R_C eps_f (25), at the steps both the state and the guidance exist
            both, si, gj = np.intersect1d(steps[m_idx], gsteps[gi], return_indices=True)
            if len(both):
                chi_c = path_angle(path.jet(gd["varpi_c"][gi][gj])).chi
                cc, scc = np.cos(chi_c), np.sin(chi_c)
                pe = eta[m_idx][si]
                med_n = pe[:, 0] - (cc * slot[0] - scc * slot[1])
                med_e = pe[:, 1] - (scc * slot[0] + cc * slot[1])
                send(f"/map/{name}/mediator", both * dt, both,
                     rr.Points2D.columns(positions=to_map(med_n, med_e),
                                         colors=np.tile((120, 120, 120), (len(both), 1)),
                                         radii=np.full(len(both), 0.1)))
            chi_d, U_dm = gd["chi_d"][gi], gd["U_dm"][gi]
            pos_g = _positions_at(steps, eta, gsteps[gi])
            if pos_g is not None:
                base = to_map(pos_g[:, 0], pos_g[:, 1])
                vec = to_map(4.0 * U_dm * np.cos(chi_d), 4.0 * U_dm * np.sin(chi_d))
                send(f"/map/{name}/desired_velocity", gt[gi], gsteps[gi],
                     rr.Arrows2D.columns(origins=base, vectors=vec, colors=np.tile(col, (len(gi), 1))))
        if len(s.cmd_step):
            rec.log(f"/thrust/{name}", rr.SeriesLines(colors=[col, tuple(c * 2 // 3 for c in col),
                                                              tuple(c // 3 for c in col)],
                                                      names=[f"{name} X", f"{name} Y", f"{name} N"]), static=True)
            send(f"/thrust/{name}", s.cmd_t, s.cmd_step, rr.Scalars.columns(scalars=s.tau))
    _log_events(rec, rr, data, send)
    return sent


def _positions_at(steps: np.ndarray, eta: np.ndarray, want: np.ndarray) -> np.ndarray | None:
    idx = np.searchsorted(steps, want)
    if len(idx) == 0 or idx.max() >= len(steps) or not np.array_equal(steps[idx], want):
        return None
    return eta[idx]


def _true_b(data: RunData, t: np.ndarray, b0: np.ndarray) -> np.ndarray:
    """The true disturbance at each time, with the run's recorded disturbance changes applied."""
    out = np.tile(b0, (len(t), 1))
    for e in data.events:
        if e.kind == "fault" and isinstance(e.detail, dict) and e.detail.get("kind") == "disturbance":
            out[t >= e.t - 1e-9] = np.array(e.detail["b"], dtype=float)
    return out


def _log_events(rec, rr, data: RunData, send) -> None:
    evs = [e for e in data.events if e.kind not in ("fault_due", "fault_applied")]
    if not evs:
        return
    t = np.array([e.t for e in evs])
    step = np.array([e.step if e.step is not None else int(round(e.t / data.scenario.timing.dt)) for e in evs])
    levels = ["WARN" if e.kind in ("fault", "member_lost", "stale", "bad_message") else "INFO" for e in evs]
    text = [f"{e.kind}" + (f" ship {e.ship}" if e.ship is not None else "") + (f": {e.detail}" if e.detail else "")
            for e in evs]
    send("/events", t, step, rr.TextLog.columns(text=text, level=levels))
    # markers on the formation-error plot at each event
    rec.log("/errors/formation/events", rr.SeriesPoints(colors=[(255, 160, 0)], markers=["Diamond"],
                                                        marker_sizes=[6.0], names=["events"]), static=True)
    send("/errors/formation/events", t, step, rr.Scalars.columns(scalars=np.zeros(len(t))))


def replay(mcap: str | Path, output: str | Path | None = None, spawn: bool = False, quiet: bool = False) -> Path:
    """Convert a run to Rerun: write `output` (default: run.rrd beside the MCAP) and/or spawn a viewer."""
    import rerun as rr

    t0 = time.perf_counter()
    data = read_run(mcap, quiet=quiet)
    t_read = time.perf_counter() - t0
    out = Path(output) if output else Path(mcap).with_suffix(".rrd")
    run = data.metadata.get("fleetsim", {}).get("run", Path(mcap).parent.name)
    rec = rr.RecordingStream(APP_ID, recording_id=run)
    bp = blueprint()
    if spawn and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        print(f"replay: no display here to open a viewer on; writing {out} instead (open it with `rerun {out}`)",
              file=sys.stderr)
        spawn = False
    if spawn:
        rec.spawn(default_blueprint=bp)
    if output is not None or not spawn:
        rec.save(str(out), default_blueprint=bp)
    sent = log_run(rec, data)
    rec.flush()
    rec.disconnect()
    if not quiet:
        rows = sum(sent.values())
        print(f"replay: read {t_read:.2f} s, {len(sent)} entities, {rows} rows, "
              f"{time.perf_counter() - t0:.2f} s in all", flush=True)
    return out
