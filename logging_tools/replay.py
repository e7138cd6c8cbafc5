"""Replay a recorded run in Rerun: the ships on the map and the guided law's errors over time.

Everything is sent columnar (whole series per entity, `send_columns`), on two timelines: simulation
time `sim_time` and plant `step`. The formation error is recomputed from the recorded states and the
scenario alone; the CLF V from the vessels' telemetry and the scenario's true disturbance; the
thrust is what the plant applied, as every recorded state says it (`tau_applied`, held over the step
that led to it; files recorded before the field existed: derived from the commands and the events,
`applied_thrust`); the other series are the vessels' telemetry. Map coordinates: Rerun's 2D view
has y pointing down, so a NED point (north, east) is drawn at (east, -north): north up, east right.

A series breaks where its source was lost: where a ship's rows stop for more than one row's
stride (a killed or frozen vessel sends no guidance) a `Clear` is logged at the first missing step,
which Rerun's time series draw as a hole instead of joining the points across it.

The layers are computed by functions of arrays (`map_layers`, `guidance_series_layers`, ...) that
return `Layer`s, sent with `send_layers`: by the replay as whole columns, by the live view
(`logging_tools.live`) in blocks of the rows that arrived. Each ship has one colour everywhere; its
layers use lighter shades of it (`SHADE`: mixed towards white, the hue kept), and every colour
stays readable on Rerun's dark and light themes.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from fleet.faults import DisturbanceFault, fault_step
from fleet.messages import Event
from fleet.metrics import (
    composition_error,
    formation_error,
    full_clf,
    run_leader,
    schedule_lag,
    slot_position,
    thrust_applied,
)
from fleet.model import disturbance_from
from fleet.paths import Path as FleetPath
from fleet.paths import path_angle
from fleet.scenario import Scenario
from logging_tools.mcap_io import RunData, ShipSeries, read_run
from logging_tools.outputs import atomic_path, same_kind
from logging_tools.style import HULL, colour, hull_outline, names_models, shade, ship_label
from logging_tools.viewer import VIEWER_WAIT_S, OpenedViewer, ViewerFailed, start_viewer

if TYPE_CHECKING:
    from types import ModuleType

    from rerun import RecordingStream
    from rerun.blueprint import Blueprint

APP_ID = "fleetsim"
LEADER_COLOUR = (230, 40, 230)  # magenta: no ship's colour, readable on dark and light backgrounds
TRUE_B_COLOUR = (150, 150, 150)  # the true disturbance, one grey line per axis
PATH_COLOUR = (150, 150, 150)
GRID_COLOUR = (128, 128, 128, 70)
MAP_RATE_HZ = 10.0  # map layers are sent at this rate; the time series at every step
TRAIL_S, TRAIL_POINTS = 20.0, 40
HEADING_M = 2.5  # the heading tick drawn from each ship's position, metres
# Shade of the ship's colour per layer: mixed towards white by f (see `shade`); never towards black,
# which vanishes on the dark theme, and not so pale that it vanishes on the light one.
SHADE = {"hull": 0.0, "position": 0.0, "trail": 0.0, "track": 0.0, "slot": 0.35, "mediator": 0.2,
         "collaborator": 0.35, "desired_velocity": 0.15, "e_tilde": 0.35, "sea": 0.35, "measured": 0.3}
CURRENT_COLOUR = (240, 190, 60)  # the water's velocity at each ship: amber, no ship's colour, on both themes
SEA_MEAN_S = 5.0  # the sea force beside b_hat: its trailing mean over this long
CURRENT_ARROW_S = 40.0  # the current's arrow on the map: how far the water goes in this time
AXES_B = ("x", "y", "N")  # earth-fixed b = [b_x, b_y, b_N]
AXES_TAU = ("X", "Y", "N")  # body-fixed tau = [X, Y, N]
V_ENTITY = "/errors/log10_V"
MAP_TITLE = "Map: north up, east right; magenta ring: the virtual leader"
EVENTS_MARKED = {"fault": "fault", "member_lost": "member lost", "member_rejoined": "member rejoined",
                 "stale": "stale command", "bad_message": "bad message"}  # markers on the error plots
EVENT_ENTITIES = ("/errors/formation/events", "/errors/log10_formation/events")
# (tab title, entity origin): titles short, in the README's symbols
ERROR_VIEWS = [("log₁₀ formation error", "/errors/log10_formation"), ("formation error [m]", "/errors/formation"),
               ("composition [m]", "/formation/composition"), ("leader U [m/s]", "/formation/leader_speed"),
               ("lag [m]", "/formation/schedule_lag")]
FORMATION_COLOUR = (230, 40, 230)  # the formation as a whole: the leader's magenta
LAW_VIEWS = [("s̃, ẽ [m]", "/errors/along_cross"), ("ω̃", "/errors/omega_tilde"), ("z_ψ [rad]", "/errors/z_psi"),
             ("|z_ν|", "/errors/z_nu_norm"), ("log₁₀ V", V_ENTITY)]
B_VIEWS = [(f"b̂_{a}, b_{a} [{'Nm' if a == 'N' else 'N'}]", f"/disturbance/{a}") for a in AXES_B]
TAU_VIEWS = [(f"τ_{a} applied [{'Nm' if a == 'N' else 'N'}]", f"/thrust/{a}") for a in AXES_TAU]
# a ship running the underactuated law (docs/underactuated.md) also has these, in the law's tabs
UNDERACTUATED_VIEWS = [("β sideslip [rad]", "/underactuated/sideslip"),
                       ("ψ_f, ψ_cmd [rad]", "/underactuated/heading"), ("ŵ [kg m/s]", "/underactuated/w_hat")]
# under [sensors] (docs/sea.md): truth against what each vessel measured, in the law's tabs too
SENSOR_VIEWS = [("ψ true, measured [rad]", "/sensors/heading"), ("|p measured − p| [m]", "/sensors/position_error")]
# a ship running a plug-in controller (docs/plugins.md): what its telemetry() gave, /plugin/<name>/<ship>
PLUGIN_VIEWS = [("plug-in telemetry", "/plugin")]
SERIES_VIEWS = ERROR_VIEWS + LAW_VIEWS + B_VIEWS + TAU_VIEWS + UNDERACTUATED_VIEWS + PLUGIN_VIEWS + SENSOR_VIEWS


def ship_name(sid: int) -> str:
    return f"ship{sid}"


def to_map(north: np.ndarray, east: np.ndarray) -> np.ndarray:
    return np.stack([np.asarray(east, dtype=float), -np.asarray(north, dtype=float)], axis=-1)


def _time_cols(rr: ModuleType, t: np.ndarray, step: np.ndarray) -> list:
    return [rr.TimeColumn("sim_time", duration=sim_time_ns(t)),
            rr.TimeColumn("step", sequence=np.asarray(step, dtype=np.int64))]


def sim_time_ns(t: np.ndarray) -> np.ndarray:
    return np.round(np.asarray(t, dtype=float) * 1e9).astype(np.int64).astype("timedelta64[ns]")


def blueprint(duration: float | None = None, active: tuple[int, int, int] = (0, 0, 0),
              underactuated: bool = False, plugin: bool = False, sensors: bool = False) -> Blueprint:
    """The layout: map and events left, the errors in the middle, disturbance and thrust right.
    Every time series shows the whole run (0 to `duration` s of simulation time) whatever the cursor.
    `active`: the tab shown first in each of the three tab groups (formation error, law, b and tau);
    `underactuated`: a ship runs the underactuated law, whose sideslip, heading reference and
    observer get tabs beside the law's; `plugin`: a ship runs a plug-in controller, whose own
    telemetry gets a tab there too; `sensors`: the vessels measure (`[sensors]`), and truth against
    measurement gets tabs there too."""
    import rerun.blueprint as rrb

    axis_x = None
    if duration is not None:
        axis_x = rrb.TimeAxis(link="Independent", view_range=rrb.TimeRange(
            start=rrb.TimeRangeBoundary.absolute(seconds=0.0),
            end=rrb.TimeRangeBoundary.absolute(seconds=float(duration))))
    whole = [rrb.VisibleTimeRange(tl, start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite())
             for tl in ("sim_time", "step")]

    def series(name: str, origin: str, corner: str = "RightTop") -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(origin=origin, name=name, axis_x=axis_x, time_ranges=whole,
                                  plot_legend=rrb.PlotLegend(corner=corner))

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(rrb.Spatial2DView(origin="/map", name=MAP_TITLE),
                         rrb.TextLogView(origin="/events", name="Events"), row_shares=[3, 1]),
            rrb.Vertical(rrb.Tabs(*[series(n, o, "LeftBottom") for n, o in ERROR_VIEWS], active_tab=active[0]),
                         rrb.Tabs(*[series(n, o) for n, o in LAW_VIEWS + (UNDERACTUATED_VIEWS if underactuated
                                                                          else [])
                                    + (PLUGIN_VIEWS if plugin else []) + (SENSOR_VIEWS if sensors else [])],
                                  active_tab=active[1]), row_shares=[1, 1]),
            rrb.Tabs(rrb.Vertical(*[series(n, o, "RightBottom") for n, o in B_VIEWS], name="b̂ and true b"),
                     rrb.Vertical(*[series(n, o) for n, o in TAU_VIEWS], name="τ applied"), active_tab=active[2]),
            column_shares=[5, 4, 3]),
        rrb.TimePanel(timeline="sim_time", state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        collapse_panels=True)


def hull_world(eta: np.ndarray, outline: np.ndarray = HULL) -> np.ndarray:
    """(N, K, 2) map coordinates of each row's hull outline (K points, Cybership II's by default)."""
    c, s = np.cos(eta[:, 2])[:, None], np.sin(eta[:, 2])[:, None]
    bx, by = outline[:, 0][None, :], outline[:, 1][None, :]
    north = eta[:, 0:1] + c * bx - s * by
    east = eta[:, 1:2] + s * bx + c * by
    return to_map(north, east).astype(np.float32)


# -- layers: what is drawn, as arrays; sent whole by the replay, in blocks by the live view -------

class Layer(NamedTuple):
    """Rows of one entity: a Rerun archetype (by name) and its per-row fields, at steps and times t."""

    entity: str
    archetype: str  # "Points2D", "LineStrips2D", "Arrows2D", "Scalars", "TextLog", "Clear"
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
            sent[ly.entity] = sent.get(ly.entity, 0) + len(ly.step)


def merge_layers(layers: list[Layer]) -> list[Layer]:
    """Layers of the same entity and archetype joined into one (rows in the order given): blocks for
    `send_layers`."""
    by: dict[tuple[str, str], list[Layer]] = {}
    for ly in layers:
        by.setdefault((ly.entity, ly.archetype), []).append(ly)
    out = []
    for (ent, arch), ls in by.items():
        if len(ls) == 1:
            out.append(ls[0])
            continue
        out.append(Layer(ent, arch, np.concatenate([x.step for x in ls]), np.concatenate([x.t for x in ls]),
                         {k: np.concatenate([x.fields[k] for x in ls]) for k in ls[0].fields}))
    return out


def _tile(col: tuple[int, ...], n: int) -> np.ndarray:
    return np.tile(np.asarray(col, dtype=np.uint8), (n, 1))


def gap_starts(steps: np.ndarray, stride: int) -> np.ndarray:
    """The first missing step of every gap: where consecutive rows are more than `stride` apart."""
    steps = np.asarray(steps, dtype=np.int64)
    if len(steps) < 2:
        return np.zeros(0, np.int64)
    d = np.diff(steps)
    return steps[:-1][d > stride] + stride


def break_layers(entities: list[str], steps: np.ndarray, dt: float, stride: int) -> list[Layer]:
    """A `Clear` on each entity at the first missing step of every gap in `steps` (see `gap_starts`):
    Rerun's time series leave a hole there instead of joining the points across the gap."""
    b = gap_starts(steps, stride)
    if len(b) == 0:
        return []
    return [Layer(e, "Clear", b, b * dt, {"is_recursive": np.zeros(len(b), bool)}) for e in entities]


def round_length(most: float) -> float:
    """The largest 1, 2 or 5 x 10^k not above `most` (> 0)."""
    return max(m * 10.0 ** math.floor(math.log10(most / m)) for m in (1.0, 2.0, 5.0))


def log_map_frame(rec: RecordingStream, rr: ModuleType, north: tuple[float, float], east: tuple[float, float]) -> float:
    """A grid of round spacing over the map's extent (north and east ranges, metres) and a scale bar
    one grid square long in its south-west corner, labelled; returns the spacing."""
    span = max(north[1] - north[0], east[1] - east[0], 1.0)
    g = round_length(span / 6.0)
    n0, n1 = math.floor(north[0] / g) * g, math.ceil(north[1] / g) * g
    e0, e1 = math.floor(east[0] / g) * g, math.ceil(east[1] / g) * g
    strips = [to_map(np.array([n, n]), np.array([e0, e1])) for n in np.arange(n0, n1 + g / 2, g)]
    strips += [to_map(np.array([n0, n1]), np.array([e, e])) for e in np.arange(e0, e1 + g / 2, g)]
    rec.log("/map/grid", rr.LineStrips2D(strips, colors=[GRID_COLOUR], radii=rr.Radius.ui_points(0.5),
                                         draw_order=-10.0), static=True)
    bar = to_map(np.array([n0 + g / 4, n0 + g / 4]), np.array([e0 + g / 4, e0 + g / 4 + g]))
    rec.log("/map/scale", rr.LineStrips2D([bar], colors=[(128, 128, 128)], radii=rr.Radius.ui_points(2.0),
                                          labels=[f"{g:g} m (grid {g:g} m)"], show_labels=True), static=True)
    return g


def log_path(rec: RecordingStream, rr: ModuleType, path: FleetPath, lo: float, hi: float) -> None:
    jp = path.jet(np.linspace(lo, hi, 2000))
    rec.log("/map/path", rr.LineStrips2D([to_map(jp.x, jp.y)], colors=[PATH_COLOUR], radii=rr.Radius.ui_points(1.0),
                                         labels=["path"], show_labels=False), static=True)


def log_ship_styles(rec: RecordingStream, rr: ModuleType, sid: int, col: tuple[int, int, int],
                    underactuated: bool = False) -> None:
    """Static series styling of one ship: its colour (and a lighter shade of it) on every plot."""
    name = ship_name(sid)
    if underactuated:
        for ent in ("/underactuated/sideslip", "/underactuated/w_hat"):
            rec.log(f"{ent}/{name}", rr.SeriesLines(colors=[col], names=[name], widths=[1.5]), static=True)
        rec.log(f"/underactuated/heading/{name}", rr.SeriesLines(
            colors=[col, shade(col, SHADE["e_tilde"])], names=[f"{name} ψ_f", f"{name} ψ_cmd"], widths=[1.5]),
            static=True)
    for ent in ("/errors/formation", "/errors/log10_formation", "/errors/omega_tilde", "/errors/z_psi",
                "/errors/z_nu_norm", V_ENTITY):
        rec.log(f"{ent}/{name}", rr.SeriesLines(colors=[col], names=[name], widths=[1.5]), static=True)
    rec.log(f"/errors/along_cross/{name}", rr.SeriesLines(colors=[col, shade(col, SHADE["e_tilde"])],
                                                          names=[f"{name} s̃", f"{name} ẽ"], widths=[1.5]),
            static=True)
    for a in AXES_B:
        rec.log(f"/disturbance/{a}/{name}", rr.SeriesLines(colors=[col], names=[f"{name} b̂_{a}"], widths=[1.5]),
                static=True)
    for a in AXES_TAU:
        rec.log(f"/thrust/{a}/{name}", rr.SeriesLines(colors=[col], names=[f"{name} τ_{a}"], widths=[1.5]),
                static=True)


def log_sea_styles(rec: RecordingStream, rr: ModuleType, sid: int, col: tuple[int, int, int]) -> None:
    """A ship's sea force b_env beside its b_hat (a lighter shade, thinner), its current on the map."""
    name = ship_name(sid)
    for a in AXES_B:
        rec.log(f"/disturbance/{a}/sea_{name}", rr.SeriesLines(colors=[shade(col, SHADE["sea"])],
                                                               names=[f"{name} sea b_{a} ({SEA_MEAN_S:g} s mean)"],
                                                               widths=[1.0]),
                static=True)


def trailing_mean(x: np.ndarray, rows: int) -> np.ndarray:
    """Each row's mean over itself and the rows - 1 before it (fewer at the start), per column."""
    c = np.cumsum(np.vstack([np.zeros((1, x.shape[1])), x]), axis=0)
    i = np.arange(1, len(x) + 1)
    lo = np.maximum(i - rows, 0)
    return (c[i] - c[lo]) / (i - lo)[:, None]


def slow_sea(s: ShipSeries, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(steps, t, b_env's trailing SEA_MEAN_S mean) from the first row with a whole window behind it."""
    rows = max(1, round(SEA_MEAN_S / dt))
    slow = trailing_mean(s.b_env, rows)[rows - 1:]
    return s.state_step[rows - 1:], s.state_t[rows - 1:], slow


def sea_layers(sid: int, s: ShipSeries, mk: np.ndarray, dt: float) -> list[Layer]:
    """The force the sea puts on the ship as its law's model sees it (b_env: what b_hat estimates),
    per axis, as its trailing SEA_MEAN_S mean: first-order waves (periods of about a second at model
    scale) average out there, leaving what an integrating estimate can follow; and the water's
    velocity at the ship on the map (at the rows mk)."""
    slow_steps, slow_t, slow = slow_sea(s, dt)
    return sea_force_layers(sid, slow_steps, slow_t, slow) + current_layers(
        sid, s.state_step[mk], s.state_t[mk], s.eta[mk], s.current[mk])


def sea_force_layers(sid: int, steps: np.ndarray, t: np.ndarray, slow: np.ndarray) -> list[Layer]:
    """Each axis of the sea force's trailing mean (rows of slow) beside the ship's b_hat."""
    name = ship_name(sid)
    return [Layer(f"/disturbance/{a}/sea_{name}", "Scalars", steps, t, {"scalars": slow[:, j]})
            for j, a in enumerate(AXES_B)]


def current_layers(sid: int, steps: np.ndarray, t: np.ndarray, eta: np.ndarray, current: np.ndarray) -> list[Layer]:
    """The water's velocity at the ship, an arrow CURRENT_ARROW_S long (where the water carries a
    floating thing in that time), at these rows."""
    n = len(steps)
    vc = current * CURRENT_ARROW_S
    return [Layer(f"/map/{ship_name(sid)}/current", "Arrows2D", steps, t,
                  {"origins": to_map(eta[:, 0], eta[:, 1]), "vectors": to_map(vc[:, 0], vc[:, 1]),
                   "colors": _tile(CURRENT_COLOUR, n), "radii": np.full(n, -1.0, np.float32),
                   "labels": np.array([f"current ({CURRENT_ARROW_S:g} s of drift)"] * n, dtype=object),
                   "show_labels": np.zeros(n, dtype=bool)})]


def sea_force_at(s: ShipSeries, steps: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """The states' b_env at these steps (a step with no state: `fallback`'s row)."""
    if s.b_env is None or len(s.state_step) == 0:
        return fallback
    idx = np.minimum(np.searchsorted(s.state_step, steps), len(s.state_step) - 1)
    ok = s.state_step[idx] == steps
    return np.where(ok[:, None], s.b_env[idx], fallback)


def log_true_b_style(rec: RecordingStream, rr: ModuleType) -> None:
    for a in AXES_B:
        rec.log(f"/disturbance/{a}/true", rr.SeriesLines(colors=[TRUE_B_COLOUR], names=[f"true b_{a}"], widths=[3.0]),
                static=True)


def log_event_styles(rec: RecordingStream, rr: ModuleType) -> None:
    """One marker style per kind of event on the error plots, named for what it marks."""
    # hues away from the first ships' red, blue and green, and each its own marker shape
    marks = {"fault": ((240, 190, 0), "Diamond"), "member_lost": ((230, 40, 230), "Cross"),
             "member_rejoined": ((0, 200, 200), "Plus"), "stale": ((150, 150, 150), "Circle"),
             "bad_message": ((180, 120, 255), "Asterisk")}
    for kind, (col, marker) in marks.items():
        for ent in EVENT_ENTITIES:
            rec.log(f"{ent}/{kind}", rr.SeriesPoints(colors=[col], markers=[marker], marker_sizes=[8.0],
                                                     names=[EVENTS_MARKED[kind]]), static=True)


def guidance_note(data: RunData) -> str:
    """What a run recorded of the guidance telemetry, when not every step ("" when every step)."""
    k = data.guidance_every
    return "" if k == 1 else f"guidance telemetry recorded every {k} steps (steps 0, {k}, {2 * k}, ...)"


def log_properties(rec: RecordingStream, rr: ModuleType, meta: dict[str, str], sc: Scenario, run: str,
                   guidance_every: int = 1) -> None:
    """The recording's name and properties (shown in the viewer's recording panel)."""
    import importlib.metadata as md

    rec.send_recording_name(run)
    props = {"run": run, "scenario": sc.name, "engine": meta.get("engine", "unknown"),
             "mode": meta.get("mode", sc.timing.mode), "fleetsim": meta.get("fleetsim") or md.version("fleetsim"),
             "ships": ", ".join(str(s) for s in sc.ship_ids), "dt_s": repr(sc.timing.dt),
             "duration_s": repr(sc.timing.duration), "lost_command": sc.lost_command,
             "guidance_every_steps": str(guidance_every)}
    rec.send_property("fleetsim", rr.AnyValues(**props))


def leader_layer(path: FleetPath, steps: np.ndarray, t: np.ndarray, w1: np.ndarray) -> Layer:
    """The virtual leader p_p(varpi_1) at the given steps (w1 = varpi_1 there): a disc over the
    lines (Rerun draws lines at 20, points at 30) and under the ships' position dots (40), larger
    than those, so it shows as a ring round the ship on it (no label:
    it would cover that ship's; the map's title names it)."""
    jl = path.jet(np.asarray(w1, dtype=float))
    n = len(steps)
    return Layer("/map/leader", "Points2D", steps, t,
                 {"positions": to_map(jl.x, jl.y), "radii": np.full(n, -8.0, np.float32),
                  "colors": _tile(LEADER_COLOUR, n), "draw_order": np.full(n, 35.0, np.float32)})


def formation_layers(sc: Scenario, sid: int, steps: np.ndarray, t: np.ndarray, eta: np.ndarray,
                     w1: np.ndarray) -> list[Layer]:
    """The formation error recomputed from states and the scenario, and its log10; w1 = varpi_1 at
    each row."""
    # formation_error reads the leader at leader[step]: give it the rows' own leader values
    err = formation_error(sc, sid, np.arange(len(steps)), eta, np.asarray(w1, dtype=float))
    name = ship_name(sid)
    return [Layer(f"/errors/formation/{name}", "Scalars", steps, t, {"scalars": err}),
            Layer(f"/errors/log10_formation/{name}", "Scalars", steps, t,
                  {"scalars": np.log10(np.maximum(err, 1e-300))})]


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
    """Hull, position (a dot of fixed screen size, labelled with the ship's id), heading tick, trail
    and slot of one ship at the map rows (steps, t, eta, w1 = varpi_1); hist_* are the states the
    trail is drawn from (sorted by step)."""
    name, n = ship_name(sid), len(steps)
    model = sc.ship(sid).model
    label = ship_label(sid, model, names_models([s.model for s in sc.ships]))
    slot_n, slot_e = slot_position(path, sc.ship(sid).slot, np.asarray(w1, dtype=float))
    pos = to_map(eta[:, 0], eta[:, 1])
    return [
        Layer(f"/map/{name}/hull", "LineStrips2D", steps, t,
              {"strips": hull_world(eta, hull_outline(model)), "colors": _tile(shade(col, SHADE["hull"]), n),
               "radii": np.full(n, -1.0, np.float32)}),
        Layer(f"/map/{name}/position", "Points2D", steps, t,
              {"positions": pos, "colors": _tile(shade(col, SHADE["position"]), n),
               "radii": np.full(n, -4.0, np.float32), "labels": np.array([label] * n, dtype=object),
               "draw_order": np.full(n, 40.0, np.float32)}),
        Layer(f"/map/{name}/heading", "Arrows2D", steps, t,
              {"origins": pos, "vectors": to_map(HEADING_M * np.cos(eta[:, 2]), HEADING_M * np.sin(eta[:, 2])),
               "colors": _tile(shade(col, SHADE["hull"]), n), "radii": np.full(n, -1.5, np.float32)}),
        Layer(f"/map/{name}/trail", "LineStrips2D", steps, t,
              {"strips": trail_strips(hist_steps, hist_eta, steps, gap),
               "colors": _tile(shade(col, SHADE["trail"]), n), "radii": np.full(n, -1.5, np.float32)}),
        Layer(f"/map/{name}/slot", "Points2D", steps, t,
              {"positions": to_map(slot_n, slot_e), "colors": _tile(shade(col, SHADE["slot"]), n),
               "radii": np.full(n, -3.0, np.float32)}),
    ]


def guidance_entities(sid: int, underactuated: bool = False) -> list[str]:
    """The series drawn from one ship's guidance: they break where its guidance stops."""
    name = ship_name(sid)
    return ([f"/errors/along_cross/{name}", f"/errors/omega_tilde/{name}", f"/errors/z_psi/{name}",
             f"/errors/z_nu_norm/{name}", f"{V_ENTITY}/{name}"] + [f"/disturbance/{a}/{name}" for a in AXES_B]
            + ([f"{o}/{name}" for _, o in UNDERACTUATED_VIEWS] if underactuated else []))


def runs_underactuated(sc: Scenario) -> bool:
    return any(sc.controller_kind(s.id) == "guided_underactuated" for s in sc.ships)


def guidance_series_layers(sc: Scenario, sid: int, gd: dict[str, np.ndarray], b_true: np.ndarray) -> list[Layer]:
    """s~ and e~, omega~, z_psi, |z_nu|, log10 V and each axis of b_hat at every guidance row (gd:
    the guidance fields as arrays, as `read_run` gives them; b_true: b at each row)."""
    name, steps, t = ship_name(sid), gd["step"], gd["t"]
    V = full_clf(sc, gd["V_g"], gd["b_hat"], b_true, sid)
    more = []
    if sc.plugin_of(sid) is not None:  # a plug-in's ship: the guidance along its track and the plug-in's own
        # telemetry; not the internals of the law run alongside (z, V, b_hat), which steer nothing
        return [Layer(f"/plugin/{k[len('telemetry.'):]}/{name}", "Scalars", steps, t, {"scalars": v})
                for k, v in gd.items() if k.startswith("telemetry.")] + [
            Layer(f"/errors/along_cross/{name}", "Scalars", steps, t,
                  {"scalars": np.column_stack([gd["s_tilde"], gd["e_tilde"]])}),
            Layer(f"/errors/omega_tilde/{name}", "Scalars", steps, t, {"scalars": gd["omega_tilde"]})]
    if sc.controller_kind(sid) == "guided_underactuated":  # its telemetry: sideslip, heading reference, observer
        more = [Layer(f"/underactuated/sideslip/{name}", "Scalars", steps, t, {"scalars": gd["sideslip"]}),
                Layer(f"/underactuated/heading/{name}", "Scalars", steps, t,
                      {"scalars": np.column_stack([gd["psi_d"], gd["psi_cmd"]])}),
                Layer(f"/underactuated/w_hat/{name}", "Scalars", steps, t, {"scalars": gd["w_hat"]})]
    return more + [
        Layer(f"/errors/along_cross/{name}", "Scalars", steps, t,
              {"scalars": np.column_stack([gd["s_tilde"], gd["e_tilde"]])}),
        Layer(f"/errors/omega_tilde/{name}", "Scalars", steps, t, {"scalars": gd["omega_tilde"]}),
        Layer(f"/errors/z_psi/{name}", "Scalars", steps, t, {"scalars": gd["z_psi"]}),
        Layer(f"/errors/z_nu_norm/{name}", "Scalars", steps, t, {"scalars": np.linalg.norm(gd["z_nu"], axis=1)}),
        Layer(f"{V_ENTITY}/{name}", "Scalars", steps, t, {"scalars": np.log10(np.maximum(V, 1e-300))}),
    ] + [Layer(f"/disturbance/{a}/{name}", "Scalars", steps, t, {"scalars": gd["b_hat"][:, j]})
         for j, a in enumerate(AXES_B)]


def sensor_layers(sid: int, col: tuple[int, int, int], gd: dict[str, np.ndarray], state_steps: np.ndarray,
                  state_eta: np.ndarray, every: int) -> list[Layer]:
    """Truth against measurement (`[sensors]`): the heading the plant integrated and the one the
    vessel's law read, and the distance between the measured and the true position, at every guidance
    row with a state; on the map, the measured position as a small lighter dot at the map rows."""
    if "eta_measured" not in gd or gd["eta_measured"].ndim != 2:
        return []
    name = ship_name(sid)
    ok, pe = positions_at(state_steps, state_eta, gd["step"])
    steps, t, em = gd["step"][ok], gd["t"][ok], gd["eta_measured"][ok]
    mk = steps % every == 0
    k = int(mk.sum())
    return [
        Layer(f"/sensors/heading/{name}", "Scalars", steps, t, {"scalars": np.column_stack([pe[:, 2], em[:, 2]])}),
        Layer(f"/sensors/position_error/{name}", "Scalars", steps, t,
              {"scalars": np.hypot(em[:, 0] - pe[:, 0], em[:, 1] - pe[:, 1])}),
        Layer(f"/map/{name}/measured", "Points2D", steps[mk], t[mk],
              {"positions": to_map(em[mk, 0], em[mk, 1]), "colors": _tile(shade(col, SHADE["measured"]), k),
               "radii": np.full(k, -2.0, np.float32), "draw_order": np.full(k, 45.0, np.float32)}),
    ]


def log_sensor_styles(rec: RecordingStream, rr: ModuleType, sid: int, col: tuple[int, int, int]) -> None:
    name = ship_name(sid)
    rec.log(f"/sensors/heading/{name}", rr.SeriesLines(colors=[col, shade(col, SHADE["measured"])],
                                                       names=[f"{name} ψ true", f"{name} ψ measured"],
                                                       widths=[1.5, 1.0]), static=True)
    rec.log(f"/sensors/position_error/{name}", rr.SeriesLines(colors=[col], names=[name], widths=[1.0]), static=True)


def true_b_layers(steps: np.ndarray, t: np.ndarray, b_true: np.ndarray) -> list[Layer]:
    """The true disturbance, once per axis (not per ship)."""
    return [Layer(f"/disturbance/{a}/true", "Scalars", steps, t, {"scalars": b_true[:, j]})
            for j, a in enumerate(AXES_B)]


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
                  "radii": np.full(n, -2.5, np.float32)})]
    ok, pe = positions_at(state_steps, state_eta, steps)
    k = int(ok.sum())
    slot = np.array(sc.ship(sid).slot)
    chi_c = path_angle(path.jet(gd["varpi_c"][ok])).chi
    cc, scc = np.cos(chi_c), np.sin(chi_c)
    med_n = pe[:, 0] - (cc * slot[0] - scc * slot[1])
    med_e = pe[:, 1] - (scc * slot[0] + cc * slot[1])
    out.append(Layer(f"/map/{name}/mediator", "Points2D", steps[ok], t[ok],
                     {"positions": to_map(med_n, med_e), "colors": _tile(shade(col, SHADE["mediator"]), k),
                      "radii": np.full(k, -2.5, np.float32)}))
    chi_d, U_dm = gd["chi_d"][ok], gd["U_dm"][ok]
    out.append(Layer(f"/map/{name}/desired_velocity", "Arrows2D", steps[ok], t[ok],
                     {"origins": to_map(pe[:, 0], pe[:, 1]),
                      "vectors": to_map(4.0 * U_dm * np.cos(chi_d), 4.0 * U_dm * np.sin(chi_d)),
                      "colors": _tile(shade(col, SHADE["desired_velocity"]), k),
                      "radii": np.full(k, -1.0, np.float32)}))
    return out


# -- the thrust the plant applied ------------------------------------------------------------------

class Membership(NamedTuple):
    """What the events say about a ship's link: steps it was lost (half-open [from, to) intervals,
    `to` None while still lost at the end) and steps it was marked stale."""

    lost: list[tuple[int, int | None]]
    stale: set[int]


def membership(events: list[Event], sid: int, dt: float) -> Membership:
    lost: list[tuple[int, int | None]] = []
    stale: set[int] = set()
    for e in events:
        if e.ship != sid:
            continue
        step = e.step if e.step is not None else fault_step(e.t, dt)
        if e.kind == "member_lost" and not (lost and lost[-1][1] is None):
            lost.append((step, None))
        elif e.kind == "member_rejoined" and lost and lost[-1][1] is None:
            lost[-1] = (lost[-1][0], step)
        elif e.kind == "stale":
            d = e.detail
            stale.add(int(d["step"]) if isinstance(d, dict) and isinstance(d.get("step"), int) else step)
    return Membership(lost, stale)


def applied_thrust(sc: Scenario, sid: int, steps: np.ndarray, t: np.ndarray, cmd_step: np.ndarray,
                   tau: np.ndarray, mem: Membership) -> np.ndarray:
    """(N, 3) tau the plant held over each of `steps` (at times t), by the plant's rules: a command
    answering step k takes effect at k; a step marked stale holds the last command; while the ship
    is lost its commands are dropped and it gets the scenario's `lost_command` (zero, or the last
    command held); before any command, zero; saturated by the ship's thrust limit at that step.
    What the log cannot tell is left out: a command dropped or delayed by a `command_loss` or
    `command_delay` fault shows as if it had landed at its step, and in realtime a command shows
    from the step it answers (the plant takes it at arrival, a step or more later)."""
    steps, cmd_step = np.asarray(steps, dtype=np.int64), np.asarray(cmd_step, dtype=np.int64)

    def lost_mask(s: np.ndarray) -> np.ndarray:
        m = np.zeros(len(s), bool)
        for a, b in mem.lost:
            m |= (s >= a) & (s < (b if b is not None else np.iinfo(np.int64).max))
        return m

    ok = ~lost_mask(cmd_step)
    if mem.stale:
        ok &= ~np.isin(cmd_step, np.fromiter(mem.stale, np.int64))
    vs, vt = cmd_step[ok], np.asarray(tau, dtype=float).reshape(-1, 3)[ok]
    src = np.searchsorted(vs, steps, side="right") - 1  # newest valid command at or before each step
    out = np.where((src >= 0)[:, None], vt[np.maximum(src, 0)] if len(vt) else 0.0, 0.0)
    if sc.lost_command == "zero":
        out[lost_mask(steps)] = 0.0
    return thrust_applied(sc, sid, np.asarray(t, dtype=float), out)


def recorded_thrust(s: ShipSeries) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """(ship, steps, t, tau) of the thrust the plant held over each step k, as state k + 1 says it
    (its `tau_applied`: after saturation, link faults and the lost-member policy alike)."""
    after = np.asarray(s.state_step)[1:]
    ok = np.diff(np.asarray(s.state_step)) == 1  # a state missing from the log leaves a hole, not a guess
    steps = after[ok] - 1
    t = np.asarray(s.state_t)[:-1][ok]
    return s.ship, steps, t, np.asarray(s.tau_applied)[1:][ok]


def thrust_layers(sid: int, steps: np.ndarray, t: np.ndarray, tau: np.ndarray) -> list[Layer]:
    name = ship_name(sid)
    return [Layer(f"/thrust/{a}/{name}", "Scalars", steps, t, {"scalars": tau[:, j]}) for j, a in enumerate(AXES_TAU)]


# -- events ----------------------------------------------------------------------------------------

def _num(x: object) -> str:
    return f"{x:.3g}" if isinstance(x, float) else str(x)


def _vec(v: object) -> str:
    return "[" + ", ".join(_num(x) for x in v) + "]" if isinstance(v, list | tuple) else str(v)


def event_text(e: Event) -> str:
    """One readable line: simulation time, kind, ship, what happened (no raw dicts, no wall times)."""
    d = e.detail if isinstance(e.detail, dict) else {}
    who = f" ship {e.ship}" if e.ship is not None else ""
    kind = e.kind
    if kind == "fault":
        fk = d.get("kind", "fault")
        extra = {"thrust_limit": lambda: f": thrust limited to {_vec(d.get('limit'))} (X N, Y N, N Nm)",
                 "disturbance": lambda: f": disturbance now b = {_vec(d.get('b'))} (N, N, Nm)",
                 "command_loss": lambda: f": commands lost with probability {_num(d.get('probability'))} "
                                         f"for {_num(d.get('duration'))} s",
                 "command_delay": lambda: f": commands delayed {_num(d.get('delay_ms'))} ms "
                                          f"for {_num(d.get('duration'))} s",
                 "freeze": lambda: f" for {_num(d.get('duration'))} s" if "duration" in d else ""}.get(fk, lambda: "")()
        body = f"fault: {fk}{who}{extra}"
    elif kind == "member_lost":
        body = f"member lost:{who}" + {"zero": ", its thrust set to zero",
                                       "hold": ", its last command held"}.get(d.get("policy"), "")
    elif kind == "member_rejoined":
        body = f"member rejoined:{who}"
    elif kind == "stale":
        body = f"stale:{who} missed its deadline, its last command held"
    elif kind == "bad_message":
        body = f"bad message{who}: {d.get('reason', '?')} on {d.get('key', '?')}"
    elif kind == "run_started":
        parts = [str(d[k]) for k in ("mode", "engine") if k in d]
        if "steps" in d:
            parts.append(f"{d['steps']} steps")
        if "ships" in d:
            parts.append("ships " + ", ".join(str(s) for s in d["ships"]))
        body = "run started" + (": " + ", ".join(parts) if parts else "")
    elif kind == "run_ended":
        parts = [f"{d['steps']} steps"] if "steps" in d else []
        for k, word in (("stale_commands", "stale commands"), ("late_answers", "late answers")):
            if d.get(k):
                parts.append(f"{d[k]} {word}")
        bad = sum(v for v in d.get("bad_messages", {}).values() if isinstance(v, int))
        if bad:
            parts.append(f"{bad} bad messages")
        body = "run ended" + (": " + ", ".join(parts) if parts else "")
    else:
        text = e.detail if isinstance(e.detail, str) else ", ".join(f"{k} {_vec(v)}" for k, v in d.items()
                                                                      if k != "wall")
        body = f"{kind.replace('_', ' ')}{who}" + (f": {text}" if text else "")
    return f"t = {e.t:.2f} s  {body}"


def event_layers(events: list[Event], dt: float, y: dict[int, tuple[np.ndarray, np.ndarray]] | None = None
                 ) -> list[Layer]:
    """The events as a text log, one line each, and a marker per marked kind on both formation-error
    plots: on the ship's own curve where `y` gives it (ship -> (steps, formation error)), else at 0
    (at the bottom of the log plot, log10 of a millimetre)."""
    evs = [e for e in events if e.kind not in ("fault_due", "fault_applied", "node_counts")]
    if not evs:
        return []
    t = np.array([e.t for e in evs])
    step = np.array([e.step if e.step is not None else fault_step(e.t, dt) for e in evs])
    levels = ["WARN" if e.kind in ("fault", "member_lost", "stale", "bad_message") else "INFO" for e in evs]
    out = [Layer("/events", "TextLog", step, t, {"text": np.array([event_text(e) for e in evs], dtype=object),
                                                 "level": np.array(levels, dtype=object)})]
    for kind in EVENTS_MARKED:
        idx = [i for i, e in enumerate(evs) if e.kind == kind]
        if not idx:
            continue
        val = np.zeros(len(idx))
        for j, i in enumerate(idx):
            s = evs[i].ship
            if y is not None and s in y and len(y[s][0]):
                ys, ye = y[s]
                val[j] = ye[min(int(np.searchsorted(ys, step[i])), len(ys) - 1)]
        ii = np.array(idx)
        out.append(Layer(f"{EVENT_ENTITIES[0]}/{kind}", "Scalars", step[ii], t[ii], {"scalars": val}))
        out.append(Layer(f"{EVENT_ENTITIES[1]}/{kind}", "Scalars", step[ii], t[ii],
                         {"scalars": np.log10(np.where(val > 0, val, 1e-3))}))
    return out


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

def whole_formation_layers(rec: RecordingStream, rr: ModuleType, data: RunData, leader: np.ndarray,
                           leader_U: np.ndarray | None, last: int) -> list[Layer]:
    """The formation as a whole, in both strategies: its composition error (max over pairs of
    members of |(p_i - p_j) - R(chi_1)(eps_f,i - eps_f,j)|), the leader's speed U and its schedule lag. Drawn only
    where every ship has a state at every step (a composition needs the whole fleet)."""
    sc = data.scenario
    steps = np.arange(last + 1)
    ships = [data.ships.get(sid) for sid in sc.ship_ids]
    if not all(s is not None and np.array_equal(s.state_step, steps) for s in ships):
        return []
    U = np.full(len(steps), sc.leader.speed) if leader_U is None else leader_U
    series = {"composition": composition_error(sc, leader, {s.ship: s.eta[:, :2] for s in ships}, steps,
                                                   data.events),
              "leader_speed": U, "schedule_lag": schedule_lag(U, sc.leader.speed, sc.timing.dt)}
    names = {"composition": "composition error", "leader_speed": "leader U", "schedule_lag": "schedule lag"}
    for key, name in names.items():
        rec.log(f"/formation/{key}", rr.SeriesLines(colors=[FORMATION_COLOUR], names=[name], widths=[2.0]),
                static=True)
    t = steps * sc.timing.dt
    return [Layer(f"/formation/{key}", "Scalars", steps, t, {"scalars": np.asarray(v, dtype=float)})
            for key, v in series.items()]


def log_run(rec: RecordingStream, data: RunData) -> dict[str, int]:
    """Send the whole run to a recording stream; returns rows sent per entity (for progress/tests)."""
    import rerun as rr

    sc = data.scenario
    path = sc.build_path()
    dt = sc.timing.dt
    sent: dict[str, int] = {}
    every = max(1, int(round(1.0 / (MAP_RATE_HZ * dt))))
    gap = max(1, int(round(TRAIL_S / TRAIL_POINTS / dt)))
    run = data.metadata.get("fleetsim", {}).get("run", data.path.parent.name)
    log_properties(rec, rr, data.metadata.get("fleetsim", {}), sc, run, data.guidance_every)
    stride = data.guidance_every  # the guidance rows' step apart, when none is missing

    last = max((int(s.state_step.max()) for s in data.ships.values() if len(s.state_step)), default=0)
    leader, leader_U = run_leader(sc, data.leader, last + 1)
    # The path over everything the leader and the collaborators visited.
    ws = [leader] + [s.guidance["varpi_c"] for s in data.ships.values() if "varpi_c" in s.guidance]
    w_lo, w_hi = min(float(w.min()) for w in ws) - 5.0, max(float(w.max()) for w in ws) + 5.0
    log_path(rec, rr, path, w_lo, w_hi)
    jp = path.jet(np.linspace(w_lo, w_hi, 500))
    norths = [jp.x] + [s.eta[:, 0] for s in data.ships.values() if len(s.state_step)]
    easts = [jp.y] + [s.eta[:, 1] for s in data.ships.values() if len(s.state_step)]
    log_map_frame(rec, rr, (min(float(np.min(n)) for n in norths), max(float(np.max(n)) for n in norths)),
                  (min(float(np.min(e)) for e in easts), max(float(np.max(e)) for e in easts)))
    lsteps = np.arange(0, last + 1, every)
    send_layers(rec, rr, [leader_layer(path, lsteps, lsteps * dt, leader[lsteps])], sent)
    log_true_b_style(rec, rr)
    # the true b is a step function: drawn at the map's rate and on both sides of every change
    ch = np.array([k for k, _ in disturbance_changes(sc, data.events)], dtype=np.int64)
    tsteps = np.unique(np.r_[lsteps, ch - 1, ch, last])
    tsteps = tsteps[(tsteps >= 0) & (tsteps <= last)]
    send_layers(rec, rr, true_b_layers(tsteps, tsteps * dt, true_disturbance(sc, data.events, tsteps)), sent)
    errors: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for i, sid in enumerate(sc.ship_ids):
        s = data.ships.get(sid)
        if s is None or len(s.state_step) == 0:
            continue
        col = colour(i)
        name = ship_name(sid)
        steps, t, eta = s.state_step, s.state_t, s.eta
        log_ship_styles(rec, rr, sid, col)
        layers = formation_layers(sc, sid, steps, t, eta, leader[steps])
        errors[sid] = (steps, layers[0].fields["scalars"])
        layers += break_layers([ly.entity for ly in layers], steps, dt, 1)
        rec.log(f"/map/{name}/track", rr.LineStrips2D([to_map(eta[:, 0], eta[:, 1])],
                                                      colors=[shade(col, SHADE["track"]) + (90,)],
                                                      radii=rr.Radius.ui_points(1.0)), static=True)
        mk = steps % every == 0
        layers += map_layers(sc, path, sid, col, steps[mk], t[mk], eta[mk], leader[steps[mk]], steps, eta, gap)
        if s.b_env is not None:
            log_sea_styles(rec, rr, sid, col)
            layers += sea_layers(sid, s, mk, dt)
        gd = s.guidance
        if gd:  # V with the sea's force where the states say it (what b_hat estimates), else the true b
            b_true = sea_force_at(s, gd["step"], true_disturbance(sc, data.events, gd["step"]))
            layers += guidance_series_layers(sc, sid, gd, b_true)
            layers += break_layers(guidance_entities(sid, sc.controller_kind(sid) == "guided_underactuated"),
                                   gd["step"], dt, stride)
            gk = gd["step"] % every == 0
            layers += guidance_map_layers(sc, path, sid, col, {k: v[gk] for k, v in gd.items()}, steps, eta)
            if sc.sensors is not None:
                log_sensor_styles(rec, rr, sid, col)
                layers += sensor_layers(sid, col, gd, steps, eta, every)
                layers += break_layers([f"{o}/{name}" for _, o in SENSOR_VIEWS], gd["step"], dt, stride)
        layers += thrust_layers(*recorded_thrust(s) if s.tau_applied is not None else
                                (sid, steps, t, applied_thrust(sc, sid, steps, t, s.cmd_step, s.tau,
                                                               membership(data.events, sid, dt))))
        send_layers(rec, rr, layers, sent)
    send_layers(rec, rr, whole_formation_layers(rec, rr, data, leader, leader_U, last), sent)
    ev = event_layers(data.events, dt, errors)
    note = guidance_note(data)
    if note:  # said where a reader of the run looks first: the events log, at the start
        zero = np.zeros(1, np.int64)
        ev.append(Layer("/events", "TextLog", zero, zero * dt, {"text": np.array([note], dtype=object),
                                                                "level": np.array(["INFO"], dtype=object)}))
    if ev:
        log_event_styles(rec, rr)
        send_layers(rec, rr, ev, sent)
    return sent


RRD_MAGIC = b"RRF2"  # the first bytes of a Rerun .rrd file (an earlier replay's may be replaced)
BIG_RUN_MESSAGES = 1_000_000  # from this size on a conversion takes long enough to announce


class Replayed(NamedTuple):
    """What `replay` did: the .rrd it wrote, and the viewer it opened on it (None: none asked for, or
    `viewer_failed` says in one line why none could be opened)."""

    path: Path
    viewer: OpenedViewer | None = None
    viewer_failed: str | None = None


def write_rrd(data: RunData, out: Path, quiet: bool = False, t_read: float = 0.0) -> dict[str, int]:
    """The whole run into `out`; returns rows sent per entity."""
    import rerun as rr

    run = data.metadata.get("fleetsim", {}).get("run", data.path.parent.name)
    rec = rr.RecordingStream(APP_ID, recording_id=run)
    bp = blueprint(data.scenario.timing.duration, underactuated=runs_underactuated(data.scenario),
                   plugin=any(data.scenario.plugin_of(s.id) is not None for s in data.scenario.ships),
                   sensors=data.scenario.sensors is not None)
    # The .rrd is written from a binary stream by fleetsim, not by Rerun's file sink: on a full disk
    # that sink blocks its flush forever, where a write here fails at once (OutputError).
    with atomic_path(out, same_kind(RRD_MAGIC)) as tmp:
        stream = rec.binary_stream()
        rec.send_blueprint(bp, make_active=False, make_default=True)
        if not quiet and sum(data.counts.values()) >= BIG_RUN_MESSAGES:
            print(f"replay: read in {t_read:.1f} s; sending {len(data.ships)} ships to Rerun...", file=sys.stderr,
                  flush=True)
        sent = log_run(rec, data)
        rec.flush()
        with open(tmp, "wb") as f:
            f.write(stream.read() or b"")
        rec.disconnect()
    return sent


def replay(mcap: str | Path, output: str | Path | None = None, spawn: bool = False, quiet: bool = False,
           viewer_wait: float = VIEWER_WAIT_S, headless: bool = False) -> Replayed:
    """Convert a run to Rerun: write `output` (default: run.rrd beside the MCAP), and with `spawn`
    open a viewer on that file (loopback only; see `start_viewer`). The file is always written first,
    so a viewer that cannot open loses nothing. A viewer `headless` has no window (tests)."""
    t0 = time.perf_counter()
    data = read_run(mcap, quiet=quiet)
    t_read = time.perf_counter() - t0
    out = Path(output) if output else Path(mcap).with_suffix(".rrd")
    sent = write_rrd(data, out, quiet, t_read)
    if not quiet:
        rows = sum(sent.values())
        note = guidance_note(data)
        print(f"replay: read {t_read:.2f} s, {len(sent)} entities, {rows} rows, "
              f"{time.perf_counter() - t0:.2f} s in all{'; ' + note if note else ''}", flush=True)
    if not spawn:
        return Replayed(out)
    try:
        return Replayed(out, start_viewer(out.resolve(), viewer_wait, headless))
    except ViewerFailed as exc:
        return Replayed(out, viewer_failed=str(exc))
