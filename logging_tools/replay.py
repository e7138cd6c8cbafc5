"""Replay a recorded run in Rerun: the ships on the map and the guided law's errors over time.

Everything is sent columnar (whole series per entity, `send_columns`), on two timelines: simulation
time `sim_time` and plant `step`. The formation error is recomputed from the recorded states and the
scenario alone; the CLF V from the vessels' telemetry and the scenario's true disturbance; the other
series are the vessels' telemetry. Map coordinates: Rerun's 2D view has y pointing down, so a NED
point (north, east) is drawn at (east, -north): north up, east right.

The layers are computed by functions of arrays (`map_layers`, `guidance_series_layers`, ...) that
return `Layer`s, sent with `send_layers`: by the replay as whole columns, by the live view
(`logging_tools.live`) in blocks of the rows that arrived. Each ship has one colour everywhere; its layers use shades of
it (`SHADE`: mixed towards white or black, the hue kept).
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from fleet.messages import Event
from fleet.metrics import formation_error, leader_track, slot_position
from fleet.paths import Path as FleetPath
from fleet.paths import path_angle
from fleet.scenario import DisturbanceFault, Scenario
from logging_tools.mcap_io import RunData, read_run
from plant.core import fault_step
from plant.model import disturbance_from

if TYPE_CHECKING:
    from types import ModuleType

    from rerun import RecordingStream
    from rerun.blueprint import Blueprint

APP_ID = "fleetsim"
PALETTE = [(230, 60, 60), (40, 120, 230), (40, 170, 80), (240, 160, 20), (150, 80, 200), (20, 180, 190),
           (200, 90, 150), (120, 120, 120), (160, 120, 40), (90, 60, 30)]
HULL = np.array([[0.63, 0.0], [0.35, 0.145], [-0.63, 0.145], [-0.63, -0.145], [0.35, -0.145], [0.63, 0.0]])
MAP_RATE_HZ = 10.0  # map layers are sent at this rate; the time series at every step
TRAIL_S, TRAIL_POINTS = 20.0, 40
# Shade of the ship's colour per layer: f > 0 mixes towards white, f < 0 towards black (see `shade`).
SHADE = {"hull": 0.0, "position": 0.0, "trail": 0.0, "track": 0.0, "slot": 0.55, "mediator": 0.3,
         "collaborator": -0.45, "desired_velocity": -0.25, "e_tilde": -0.5, "b_true": -0.6,
         "tau_Y": -1 / 3, "tau_N": -2 / 3}
V_ENTITY = "/errors/log10_V"
V_LABEL = "log10 V, V = V_g + b~^T Gamma^-1 b~ / 2: the full CLF (7), b~ = b_hat - true b"
SERIES_VIEWS = [
    ("Formation error |R(chi_1)^T (p - p_1) - eps_f| [m]", "/errors/formation"),
    ("Along-track s~ and cross-track e~ [m]", "/errors/along_cross"),
    ("Synchronization omega~", "/errors/omega_tilde"),
    ("Heading error z_psi [rad]", "/errors/z_psi"),
    ("|z_nu|", "/errors/z_nu_norm"),
    (V_LABEL, V_ENTITY),
    ("Disturbance estimate b_hat and true b", "/estimate/b"),
    ("Thrust tau [N, N, Nm]", "/thrust"),
]


def colour(i: int) -> tuple[int, int, int]:
    return PALETTE[i % len(PALETTE)]


def shade(col: tuple[int, int, int], f: float) -> tuple[int, int, int]:
    """The colour mixed towards white by f (0 < f <= 1) or towards black by -f (f < 0)."""
    if f >= 0:
        return tuple(int(round(c + f * (255 - c))) for c in col)
    return tuple(int(round(c * (1.0 + f))) for c in col)


def ship_name(sid: int) -> str:
    return f"ship{sid}"


def to_map(north: np.ndarray, east: np.ndarray) -> np.ndarray:
    return np.stack([np.asarray(east, dtype=float), -np.asarray(north, dtype=float)], axis=-1)


def _time_cols(rr: ModuleType, t: np.ndarray, step: np.ndarray) -> list:
    return [rr.TimeColumn("sim_time", duration=sim_time_ns(t)),
            rr.TimeColumn("step", sequence=np.asarray(step, dtype=np.int64))]


def sim_time_ns(t: np.ndarray) -> np.ndarray:
    return np.round(np.asarray(t, dtype=float) * 1e9).astype(np.int64).astype("timedelta64[ns]")


def blueprint() -> Blueprint:
    import rerun.blueprint as rrb

    views = [rrb.TimeSeriesView(origin=o, name=n) for n, o in SERIES_VIEWS]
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


# -- layers: what is drawn, as arrays; sent whole by the replay, in blocks by the live view -------

class Layer(NamedTuple):
    """Rows of one entity: a Rerun archetype (by name) and its per-row fields, at steps and times t."""

    entity: str
    archetype: str  # "Points2D", "LineStrips2D", "Arrows2D", "Scalars", "TextLog"
    step: np.ndarray
    t: np.ndarray
    fields: dict[str, np.ndarray]


def send_layers(rec: RecordingStream, rr: ModuleType, layers: list[Layer], sent: dict[str, int] | None = None) -> None:
    """Every layer as whole columns (one `send_columns` per entity)."""
    for ly in layers:
        if len(ly.step) == 0:
            continue
        arch = getattr(rr, ly.archetype)
        rec.send_columns(ly.entity, indexes=_time_cols(rr, ly.t, ly.step), columns=arch.columns(**ly.fields))
        if sent is not None:
            sent[ly.entity] = len(ly.step)


def merge_layers(layers: list[Layer]) -> list[Layer]:
    """Layers of the same entity joined into one (rows in the order given): blocks for `send_layers`."""
    by: dict[str, list[Layer]] = {}
    for ly in layers:
        by.setdefault(ly.entity, []).append(ly)
    out = []
    for ent, ls in by.items():
        if len(ls) == 1:
            out.append(ls[0])
            continue
        out.append(Layer(ent, ls[0].archetype, np.concatenate([x.step for x in ls]), np.concatenate([x.t for x in ls]),
                         {k: np.concatenate([x.fields[k] for x in ls]) for k in ls[0].fields}))
    return out


def _tile(col: tuple[int, ...], n: int) -> np.ndarray:
    return np.tile(np.asarray(col, dtype=np.uint8), (n, 1))


def log_path(rec: RecordingStream, rr: ModuleType, path: FleetPath, lo: float, hi: float) -> None:
    jp = path.jet(np.linspace(lo, hi, 2000))
    rec.log("/map/path", rr.LineStrips2D([to_map(jp.x, jp.y)], colors=[(150, 150, 150)], radii=0.05), static=True)


def log_ship_styles(rec: RecordingStream, rr: ModuleType, sid: int, col: tuple[int, int, int]) -> None:
    """Static series styling of one ship: its colour (and shades of it) on every plot."""
    name = ship_name(sid)
    for ent in ("/errors/formation", "/errors/omega_tilde", "/errors/z_psi", "/errors/z_nu_norm", V_ENTITY):
        rec.log(f"{ent}/{name}", rr.SeriesLines(colors=[col], names=[name]), static=True)
    rec.log(f"/errors/along_cross/{name}", rr.SeriesLines(colors=[col, shade(col, SHADE["e_tilde"])],
                                                          names=[f"{name} s~", f"{name} e~"]), static=True)
    rec.log(f"/estimate/b/{name}", rr.SeriesLines(colors=[col] * 3 + [shade(col, SHADE["b_true"])] * 3,
                                                  names=[f"{name} b_hat_{a}" for a in "xyN"]
                                                  + [f"{name} b_{a} (true)" for a in "xyN"]), static=True)
    rec.log(f"/thrust/{name}", rr.SeriesLines(colors=[col, shade(col, SHADE["tau_Y"]), shade(col, SHADE["tau_N"])],
                                              names=[f"{name} X", f"{name} Y", f"{name} N"]), static=True)


def log_event_style(rec: RecordingStream, rr: ModuleType) -> None:
    rec.log("/errors/formation/events", rr.SeriesPoints(colors=[(255, 160, 0)], markers=["Diamond"],
                                                        marker_sizes=[6.0], names=["events"]), static=True)


def leader_layer(path: FleetPath, steps: np.ndarray, t: np.ndarray, w1: np.ndarray) -> Layer:
    """The virtual leader p_p(varpi_1) at the given steps (w1 = varpi_1 there)."""
    jl = path.jet(np.asarray(w1, dtype=float))
    n = len(steps)
    return Layer("/map/leader", "Points2D", steps, t,
                 {"positions": to_map(jl.x, jl.y), "radii": np.full(n, 0.25), "colors": _tile((0, 0, 0), n)})


def formation_layer(sc: Scenario, sid: int, steps: np.ndarray, t: np.ndarray, eta: np.ndarray,
                    w1: np.ndarray) -> Layer:
    """The formation error recomputed from states and the scenario; w1 = varpi_1 at each row."""
    # formation_error reads the leader at leader[step]: give it the rows' own leader values
    err = formation_error(sc, sid, np.arange(len(steps)), eta, np.asarray(w1, dtype=float))
    return Layer(f"/errors/formation/{ship_name(sid)}", "Scalars", steps, t, {"scalars": err})


def trail_strips(hist_steps: np.ndarray, hist_eta: np.ndarray, at_steps: np.ndarray, gap: int) -> np.ndarray:
    """(N, TRAIL_POINTS, 2): for each step, the positions at that step and TRAIL_POINTS - 1 earlier
    ones, `gap` steps apart (clipped to the first one known; a missing step: the next one known)."""
    want = np.asarray(at_steps)[:, None] - gap * np.arange(TRAIL_POINTS)[None, ::-1]
    want = np.maximum(want, hist_steps[0])
    idx = np.minimum(np.searchsorted(hist_steps, want), len(hist_steps) - 1)
    return to_map(hist_eta[idx, 0], hist_eta[idx, 1]).astype(np.float32)


def map_layers(sc: Scenario, path: FleetPath, sid: int, col: tuple[int, int, int], steps: np.ndarray, t: np.ndarray,
               eta: np.ndarray, w1: np.ndarray, hist_steps: np.ndarray, hist_eta: np.ndarray,
               gap: int) -> list[Layer]:
    """Hull, position, trail and slot of one ship at the map rows (steps, t, eta, w1 = varpi_1);
    hist_* are the states the trail is drawn from (sorted by step)."""
    name, n = ship_name(sid), len(steps)
    slot_n, slot_e = slot_position(path, sc.ship(sid).slot, np.asarray(w1, dtype=float))
    return [
        Layer(f"/map/{name}/hull", "LineStrips2D", steps, t,
              {"strips": hull_world(eta), "colors": _tile(shade(col, SHADE["hull"]), n)}),
        Layer(f"/map/{name}/position", "Points2D", steps, t,
              {"positions": to_map(eta[:, 0], eta[:, 1]), "colors": _tile(shade(col, SHADE["position"]), n),
               "radii": np.full(n, 0.08)}),
        Layer(f"/map/{name}/trail", "LineStrips2D", steps, t,
              {"strips": trail_strips(hist_steps, hist_eta, steps, gap),
               "colors": _tile(shade(col, SHADE["trail"]), n)}),
        Layer(f"/map/{name}/slot", "Points2D", steps, t,
              {"positions": to_map(slot_n, slot_e), "colors": _tile(shade(col, SHADE["slot"]), n),
               "radii": np.full(n, 0.15)}),
    ]


def full_clf(sc: Scenario, V_g: np.ndarray, b_hat: np.ndarray, b_true: np.ndarray) -> np.ndarray:
    """The whole control-loop CLF, eq. (7), at each row: V = V_g + b~^T Gamma^-1 b~ / 2, b~ = b_hat - b.

    V_g = (z_psi^2 + z_nu^T M z_nu)/2 is the part a vessel evaluates and reports (fleet.law.guided_law);
    b_hat (the vessel's estimate) and b (the true disturbance) are both earth-fixed, Gamma is the
    scenario's adaptation gain."""
    bt = np.asarray(b_hat, dtype=float) - np.asarray(b_true, dtype=float)
    gamma_inv = np.linalg.inv(np.array(sc.gains.Gamma, dtype=float))
    return np.asarray(V_g, dtype=float) + 0.5 * np.einsum("ni,ij,nj->n", bt, gamma_inv, bt)


def guidance_series_layers(sc: Scenario, sid: int, gd: dict[str, np.ndarray], b_true: np.ndarray) -> list[Layer]:
    """s~ and e~, omega~, z_psi, |z_nu|, log10 V and b_hat beside the true b, at every guidance row
    (gd: the guidance fields as arrays, as `read_run` gives them; b_true: b at each row)."""
    name, steps, t = ship_name(sid), gd["step"], gd["t"]
    V = full_clf(sc, gd["V_g"], gd["b_hat"], b_true)
    return [
        Layer(f"/errors/along_cross/{name}", "Scalars", steps, t,
              {"scalars": np.column_stack([gd["s_tilde"], gd["e_tilde"]])}),
        Layer(f"/errors/omega_tilde/{name}", "Scalars", steps, t, {"scalars": gd["omega_tilde"]}),
        Layer(f"/errors/z_psi/{name}", "Scalars", steps, t, {"scalars": gd["z_psi"]}),
        Layer(f"/errors/z_nu_norm/{name}", "Scalars", steps, t, {"scalars": np.linalg.norm(gd["z_nu"], axis=1)}),
        Layer(f"{V_ENTITY}/{name}", "Scalars", steps, t, {"scalars": np.log10(np.maximum(V, 1e-300))}),
        Layer(f"/estimate/b/{name}", "Scalars", steps, t, {"scalars": np.column_stack([gd["b_hat"], b_true])}),
    ]


def positions_at(steps: np.ndarray, eta: np.ndarray, want: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(mask over want, eta rows): the states at those of the wanted steps that have one."""
    if len(steps) == 0:
        return np.zeros(len(want), bool), np.zeros((0, 3))
    idx = np.minimum(np.searchsorted(steps, want), len(steps) - 1)
    ok = steps[idx] == want
    return ok, eta[idx[ok]]


def guidance_map_layers(sc: Scenario, path: FleetPath, sid: int, col: tuple[int, int, int], gd: dict[str, np.ndarray],
                        state_steps: np.ndarray, state_eta: np.ndarray) -> list[Layer]:
    """Collaborator p_p(varpi_c), mediator p_m = p - R_C eps_f, eq. (25), and the mediator's desired
    velocity U_dm [cos chi_d, sin chi_d] (drawn 4x, at the ship) at the guidance rows in gd; the
    last two only where the ship's state at that step is known (state_steps sorted)."""
    name, steps, t, n = ship_name(sid), gd["step"], gd["t"], len(gd["step"])
    jc = path.jet(gd["varpi_c"])
    out = [Layer(f"/map/{name}/collaborator", "Points2D", steps, t,
                 {"positions": to_map(jc.x, jc.y), "colors": _tile(shade(col, SHADE["collaborator"]), n),
                  "radii": np.full(n, 0.1)})]
    ok, pe = positions_at(state_steps, state_eta, steps)
    k = int(ok.sum())
    slot = np.array(sc.ship(sid).slot)
    chi_c = path_angle(path.jet(gd["varpi_c"][ok])).chi
    cc, scc = np.cos(chi_c), np.sin(chi_c)
    med_n = pe[:, 0] - (cc * slot[0] - scc * slot[1])
    med_e = pe[:, 1] - (scc * slot[0] + cc * slot[1])
    out.append(Layer(f"/map/{name}/mediator", "Points2D", steps[ok], t[ok],
                     {"positions": to_map(med_n, med_e), "colors": _tile(shade(col, SHADE["mediator"]), k),
                      "radii": np.full(k, 0.1)}))
    chi_d, U_dm = gd["chi_d"][ok], gd["U_dm"][ok]
    out.append(Layer(f"/map/{name}/desired_velocity", "Arrows2D", steps[ok], t[ok],
                     {"origins": to_map(pe[:, 0], pe[:, 1]),
                      "vectors": to_map(4.0 * U_dm * np.cos(chi_d), 4.0 * U_dm * np.sin(chi_d)),
                      "colors": _tile(shade(col, SHADE["desired_velocity"]), k)}))
    return out


def thrust_layer(sid: int, steps: np.ndarray, t: np.ndarray, tau: np.ndarray) -> Layer:
    return Layer(f"/thrust/{ship_name(sid)}", "Scalars", steps, t, {"scalars": tau})


def event_layers(events: list[Event], dt: float) -> list[Layer]:
    """The events as a text log, and a marker on the formation-error plot at each."""
    evs = [e for e in events if e.kind not in ("fault_due", "fault_applied")]
    if not evs:
        return []
    t = np.array([e.t for e in evs])
    step = np.array([e.step if e.step is not None else int(round(e.t / dt)) for e in evs])
    levels = ["WARN" if e.kind in ("fault", "member_lost", "stale", "bad_message") else "INFO" for e in evs]
    text = [f"{e.kind}" + (f" ship {e.ship}" if e.ship is not None else "") + (f": {e.detail}" if e.detail else "")
            for e in evs]
    return [Layer("/events", "TextLog", step, t, {"text": np.array(text, dtype=object),
                                                  "level": np.array(levels, dtype=object)}),
            Layer("/errors/formation/events", "Scalars", step, t, {"scalars": np.zeros(len(t))})]


# -- the true disturbance --------------------------------------------------------------------------

def disturbance_changes(sc: Scenario, events: list[Event]) -> list[tuple[int, np.ndarray]]:
    """(first step, b) of every change of the true disturbance: the scenario's `disturbance` faults
    at the step the plant applies them, with the step and b of the plant's recorded `fault` event
    where there is one (a recording that lost the event still has the scenario)."""
    dt = sc.timing.dt
    changes = {fault_step(f.t, dt): disturbance_from(f.magnitude, f.from_deg)
               for f in sc.faults if isinstance(f, DisturbanceFault)}
    for e in events:
        d = e.detail
        if e.kind == "fault" and isinstance(d, dict) and d.get("kind") == "disturbance" and "b" in d:
            step = e.step if e.step is not None else fault_step(e.t, dt)
            changes[step] = np.array(d["b"], dtype=float)
    return sorted(changes.items(), key=lambda kv: kv[0])


def true_disturbance(sc: Scenario, events: list[Event], steps: np.ndarray) -> np.ndarray:
    """(N, 3) earth-fixed b acting from each step on (over [t_k, t_k+1]), faults applied."""
    steps = np.asarray(steps)
    out = np.tile(sc.b(), (len(steps), 1))
    for k, b in disturbance_changes(sc, events):
        out[steps >= k] = b
    return out


# -- the replay ------------------------------------------------------------------------------------

def log_run(rec: RecordingStream, data: RunData) -> dict[str, int]:
    """Send the whole run to a recording stream; returns rows sent per entity (for progress/tests)."""
    import rerun as rr

    sc = data.scenario
    path = sc.build_path()
    dt = sc.timing.dt
    sent: dict[str, int] = {}
    every = max(1, int(round(1.0 / (MAP_RATE_HZ * dt))))
    gap = max(1, int(round(TRAIL_S / TRAIL_POINTS / dt)))

    last = max((int(s.state_step.max()) for s in data.ships.values() if len(s.state_step)), default=0)
    leader = leader_track(sc, last + 1)
    # The path over everything the leader and the collaborators visited.
    ws = [leader] + [s.guidance["varpi_c"] for s in data.ships.values() if "varpi_c" in s.guidance]
    log_path(rec, rr, path, min(float(w.min()) for w in ws) - 5.0, max(float(w.max()) for w in ws) + 5.0)
    lsteps = np.arange(0, last + 1, every)
    send_layers(rec, rr, [leader_layer(path, lsteps, lsteps * dt, leader[lsteps])], sent)
    for i, sid in enumerate(sc.ship_ids):
        s = data.ships.get(sid)
        if s is None or len(s.state_step) == 0:
            continue
        col = colour(i)
        name = ship_name(sid)
        steps, t, eta = s.state_step, s.state_t, s.eta
        log_ship_styles(rec, rr, sid, col)
        layers = [formation_layer(sc, sid, steps, t, eta, leader[steps])]
        rec.log(f"/map/{name}/track", rr.LineStrips2D([to_map(eta[:, 0], eta[:, 1])],
                                                      colors=[shade(col, SHADE["track"]) + (90,)], radii=0.02),
                static=True)
        mk = steps % every == 0
        layers += map_layers(sc, path, sid, col, steps[mk], t[mk], eta[mk], leader[steps[mk]], steps, eta, gap)
        gd = s.guidance
        if gd:
            layers += guidance_series_layers(sc, sid, gd, true_disturbance(sc, data.events, gd["step"]))
            gk = gd["step"] % every == 0
            layers += guidance_map_layers(sc, path, sid, col, {k: v[gk] for k, v in gd.items()}, steps, eta)
        if len(s.cmd_step):
            layers.append(thrust_layer(sid, s.cmd_step, s.cmd_t, s.tau))
        send_layers(rec, rr, layers, sent)
    ev = event_layers(data.events, dt)
    if ev:
        log_event_style(rec, rr)
        send_layers(rec, rr, ev, sent)
    return sent


BIG_RUN_MESSAGES = 1_000_000  # from this size on a conversion takes long enough to announce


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
    if not quiet and sum(data.counts.values()) >= BIG_RUN_MESSAGES:
        print(f"replay: read in {t_read:.1f} s; sending {len(data.ships)} ships to Rerun...", file=sys.stderr,
              flush=True)
    sent = log_run(rec, data)
    rec.flush()
    rec.disconnect()
    if not quiet:
        rows = sum(sent.values())
        print(f"replay: read {t_read:.2f} s, {len(sent)} entities, {rows} rows, "
              f"{time.perf_counter() - t0:.2f} s in all", flush=True)
    return out
