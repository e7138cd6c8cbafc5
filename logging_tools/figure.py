"""A picture of a run with no viewer: the map and the formation errors in one SVG file.

Rerun is where a run is explored; this is how one is looked at in a browser, a report or a CI
artifact. `fleet run` writes `runs/<run>/run.svg` beside the MCAP; `fleet figure RUN.mcap [-o F.svg]`
draws any recorded run. `run_svg(data)` is pure: the SVG text from the run's arrays.

Left, the map as the paper's Figure 3 draws it (north up, east right, one scale for both): the path,
each ship's track in its replay colour, its hull every 20 s and at the end, where it started, its
slot and the virtual leader at the end. Right, each ship's formation error |R(χ₁)ᵀ(p − p₁) − ε_f|
(from the states and the scenario alone, as the report computes it) against time on a log scale,
dashed, the composition error over the pairs of members (fleet.metrics.composition_error),
the 0.1 m slot tolerance, and the run's faults and membership events as marks on the time axis
(events at one time share a mark; labels are stacked and kept inside the panel, see
`place_event_labels`, and none covers another: `text_box` estimates each one's box).
Long series are thinned to about MAX_POINTS vertices; for the errors each kept vertex is the largest
of its stretch, so no peak is lost. Each panel's group carries its axes (`data-*` attributes), so
what is drawn can be read back as numbers (the tests do).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from html import escape
from pathlib import Path

import numpy as np

from fleet.messages import Event
from fleet.metrics import SLOT_TOLERANCE, composition_error, formation_error, run_leader, slot_position
from logging_tools.mcap_io import RunData
from logging_tools.outputs import OutputError, same_kind, write_atomic
from logging_tools.replay import hull_world
from logging_tools.style import HULL, colour, hull_outline, names_models, shade, ship_label

MAX_POINTS = 1500
HULL_EVERY_S = 20.0
MIN_HULL_PX = 18.0  # a hull drawn shorter than this is enlarged to it (and the map's title says how much)
START_R = 4.0  # px, the start mark
SHIP_FONT = 12.0  # px, the ship ids on the map
HULL_LENGTH_M = float(HULL[:, 0].max() - HULL[:, 0].min())  # bow to stern of the outline drawn
WIDTH, HEIGHT = 1140, 570
MAP_BOX = (60.0, 60.0, 460.0, 460.0)  # x, y, width, height of the map panel (px)
ERR_BOX = (610.0, 60.0, 500.0, 420.0)
EVENT_KINDS = {"fault", "member_lost", "member_rejoined"}
LEGEND_MAX = 7  # ship names in the legend row
EVENT_FONT = 11.0  # px, the event labels
EVENT_ROW = 13.0  # px between stacked event labels
# A text's box is estimated from its length: CHAR_EM font sizes per character (DejaVu Sans, the usual
# sans-serif, draws a digit 0.636 wide and most labels narrower on average), ASCENT above the
# baseline and DESCENT below it.
CHAR_EM, ASCENT, DESCENT = 0.64, 0.8, 0.25
Box = tuple[float, float, float, float]  # x0, y0, x1, y1 (px)


def text_box(x: float, y: float, size: float, text: str, anchor: str = "start") -> Box:
    """The estimated box of a text drawn at (x, y) (its baseline) with this font size and anchor."""
    w = CHAR_EM * size * len(text)
    x0 = {"start": x, "middle": x - w / 2, "end": x - w}[anchor]
    return (x0, y - ASCENT * size, x0 + w, y + DESCENT * size)


def overlaps(a: Box, b: Box, pad: float = 1.0) -> bool:
    return a[0] < b[2] + pad and b[0] < a[2] + pad and a[1] < b[3] + pad and b[1] < a[3] + pad


def inside(a: Box, box: tuple[float, float, float, float]) -> bool:
    x, y, w, h = box
    return a[0] >= x and a[1] >= y and a[2] <= x + w and a[3] <= y + h


def segments(px: np.ndarray) -> np.ndarray:
    """(n - 1, 4) segments x0, y0, x1, y1 of a polyline's vertices (n, 2), in pixels."""
    px = np.asarray(px, dtype=float)
    return np.c_[px[:-1], px[1:]] if len(px) > 1 else np.zeros((0, 4))


def crosses(b: Box, segs: np.ndarray, pad: float = 1.0) -> bool:
    """Whether any of the segments passes through the box (grown by `pad`): Liang-Barsky clipping."""
    if not len(segs):
        return False
    x0, y0, x1, y1 = b[0] - pad, b[1] - pad, b[2] + pad, b[3] + pad
    sx, sy = segs[:, 0], segs[:, 1]
    dx, dy = segs[:, 2] - sx, segs[:, 3] - sy
    lo, hi = np.zeros(len(segs)), np.ones(len(segs))
    ok = np.ones(len(segs), dtype=bool)
    for p, q in ((-dx, sx - x0), (dx, x1 - sx), (-dy, sy - y0), (dy, y1 - sy)):
        par = p == 0
        ok &= ~(par & (q < 0))
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.where(par, 0.0, q / np.where(par, 1.0, p))
        lo = np.where(~par & (p < 0), np.maximum(lo, r), lo)
        hi = np.where(~par & (p > 0), np.minimum(hi, r), hi)
    return bool(np.any(ok & (lo <= hi)))


def _boxes(candidates: list[tuple[float, float, str]], text: str, size: float) -> np.ndarray:
    """text_box of each candidate, as rows of an array (the same arithmetic, so the same floats)."""
    w = CHAR_EM * size * len(text)
    shift = {"start": 0.0, "middle": w / 2, "end": w}
    xy = np.array([(x, y) for x, y, _ in candidates], dtype=float).reshape(-1, 2)
    x0 = xy[:, 0] - np.array([shift[a] for _, _, a in candidates], dtype=float)
    return np.c_[x0, xy[:, 1] - ASCENT * size, x0 + w, xy[:, 1] + DESCENT * size]


def free_spot(candidates: list[tuple[float, float, str]], text: str, size: float, panel: tuple[float, ...],
              taken: list[Box], segs: np.ndarray,
              prefer: Callable[[Box], bool] | None = None) -> tuple[float, float, str, Box] | None:
    """The first (x, y, anchor) whose text stays in the panel, covers nothing taken and no curve;
    with `prefer`, the first such one that it prefers, else the first."""
    if not candidates:
        return None
    boxes = _boxes(candidates, text, size)
    x, y, w, h = panel
    ok = (boxes[:, 0] >= x) & (boxes[:, 1] >= y) & (boxes[:, 2] <= x + w) & (boxes[:, 3] <= y + h)
    if len(taken) and ok.any():  # overlaps() of every candidate with every box taken, at once
        t = np.asarray(taken, dtype=float)
        c = boxes[ok]
        hit = ((c[:, None, 0] < t[None, :, 2] + 1.0) & (t[None, :, 0] < c[:, None, 2] + 1.0)
               & (c[:, None, 1] < t[None, :, 3] + 1.0) & (t[None, :, 1] < c[:, None, 3] + 1.0)).any(axis=1)
        ok[np.flatnonzero(ok)[hit]] = False
    later = []  # free of boxes but not preferred: tried, in order, once no preferred one is free
    for i in np.flatnonzero(ok):
        b = (float(boxes[i, 0]), float(boxes[i, 1]), float(boxes[i, 2]), float(boxes[i, 3]))
        if prefer is not None and not prefer(b):
            later.append((i, b))
        elif not crosses(b, segs):
            return (*candidates[i], b)
    for i, b in later:
        if not crosses(b, segs):
            return (*candidates[i], b)
    return None


def label_spot(places: list[tuple[float, float, str]], text: str, size: float, panel: tuple[float, ...],
               taken: list[Box], segs: np.ndarray,
               prefer: Callable[[Box], bool] | None = None) -> tuple[float, float, str, Box]:
    """The first of `places` free of everything (`free_spot`, the preferred ones first); else the
    free place in the panel nearest the first of them (a grid every 6 px); else the first place free
    of what is taken, curves or not; else the first place in the panel. The grid is searched
    outward from the first preferred place (the first place if none is)."""
    x, y, _ = places[0]
    if prefer is not None:
        boxes = _boxes(places, text, size)
        x, y, _ = next((q for q, b in zip(places, boxes, strict=True) if prefer(tuple(map(float, b)))), places[0])
    x0, y0, w, h = panel
    none = np.zeros((0, 4))
    grid: list[tuple[float, float, str]] = []
    for curves, on_grid in ((segs, False), (segs, True), (none, False), (none, True)):
        if on_grid and not grid:
            gx, gy = np.meshgrid(np.arange(x0, x0 + w, 6.0), np.arange(y0 + 12, y0 + h, 6.0))
            order = np.argsort(np.hypot(gx - x, gy - y), axis=None)
            grid = [(float(gx.flat[i]), float(gy.flat[i]), a) for i in order for a in ("start", "end")]
        spot = free_spot(grid if on_grid else places, text, size, panel, taken, curves,
                         None if on_grid else prefer)
        if spot is not None:
            return spot
    return (*grid[0], text_box(grid[0][0], grid[0][1], size, text, grid[0][2]))


def around(cx: float, cy: float, radii: tuple[float, ...] = (9.0, 16.0, 26.0, 40.0)) -> list[tuple[float, float, str]]:
    """Places for a label beside a point: right, left, below, above, then the diagonals, ever further."""
    out = []
    for r in radii:
        out += [(cx + r, cy + 4, "start"), (cx - r, cy + 4, "end"), (cx, cy + r + 9, "middle"),
                (cx, cy - r, "middle"), (cx + r, cy + r + 6, "start"), (cx - r, cy + r + 6, "end"),
                (cx + r, cy - r + 2, "start"), (cx - r, cy - r + 2, "end")]
    return out


class NearestTrack:
    """Which track a point is nearest: every track's vertices (px) in one array, each tagged with its
    ship, so that one call measures a point against all of them."""

    def __init__(self, tracks: dict[int, np.ndarray]):
        self.ids = list(tracks)
        self.points = np.concatenate([np.asarray(tracks[k], dtype=float).reshape(-1, 2) for k in self.ids])
        self.starts = np.cumsum([0] + [len(np.asarray(tracks[k]).reshape(-1, 2)) for k in self.ids])[:-1]

    def is_own(self, b: Box, own: int) -> bool:
        """Whether the box's centre is nearer the track `own` than any other track."""
        c = ((b[0] + b[2]) / 2, (b[1] + b[3]) / 2)
        d = np.minimum.reduceat(np.hypot(self.points[:, 0] - c[0], self.points[:, 1] - c[1]), self.starts)
        return bool(d[self.ids.index(own)] == d.min())


def place_event_labels(xs: list[float], labels: list[str], box: tuple[float, float, float, float],
                       taken: list[Box], curves: np.ndarray | None = None) -> list[tuple[float, float, str]]:
    """(x, y, anchor) for each label of a mark at xs (sorted), in the panel `box`: right of its line,
    or left of it where it would leave the panel, in the top row where it meets no other label,
    nothing in `taken` and none of the `curves` (segments); where every row in the panel's top half
    meets a curve, the top row free of labels; a label with no free row at all goes in the last."""
    x0, y0, w, h = box
    rows = max(1, int((h / 2) // EVENT_ROW))
    placed: list[Box] = list(taken)
    out = []
    none = np.zeros((0, 4))
    for xx, label in zip(xs, labels, strict=True):
        choice = None
        for segs in ((none if curves is None else curves), none):
            for r in range(rows):
                y = y0 + 14 + r * EVENT_ROW
                choice = free_spot([(xx + 3, y, "start"), (xx - 3, y, "end")], label, EVENT_FONT, box, placed, segs)
                if choice:
                    break
            if choice:
                break
        if choice is None:  # no room: the last row, on the side that stays in the panel
            y = y0 + 14 + (rows - 1) * EVENT_ROW
            anchor = "start" if text_box(xx + 3, y, EVENT_FONT, label)[2] <= x0 + w else "end"
            x = xx + 3 if anchor == "start" else xx - 3
            choice = (x, y, anchor, text_box(x, y, EVENT_FONT, label, anchor))
        placed.append(choice[3])
        out.append(choice[:3])
    return out


def _text(value: object) -> str:
    """Text for the SVG: escaped, and with the control characters XML 1.0 forbids made visible."""
    return escape("".join(ch if ch >= " " or ch in "\t\n\r" else "\ufffd" for ch in str(value)))


def _rgb(col: tuple[int, int, int]) -> str:
    return f"rgb({col[0]},{col[1]},{col[2]})"


def _points(xy: np.ndarray) -> str:
    return " ".join(f"{x:.2f},{y:.2f}" for x, y in xy)


def thin_stride(n: int, most: int = MAX_POINTS) -> np.ndarray:
    """Indices of about `most` evenly spaced samples of n, the first and the last included."""
    if n <= most:
        return np.arange(n)
    return np.unique(np.r_[np.arange(0, n, int(math.ceil(n / most))), n - 1])


def thin_peaks(y: np.ndarray, most: int = MAX_POINTS) -> np.ndarray:
    """Indices of about `most` samples: the largest of each stretch, and the first and the last."""
    n = len(y)
    if n <= most:
        return np.arange(n)
    k = int(math.ceil(n / most))
    starts = np.arange(0, n, k)
    peaks = [s + int(np.argmax(y[s:s + k])) for s in starts]
    return np.unique(np.r_[0, peaks, n - 1])


class MapAxes:
    """(north, east) in metres to panel pixels: east to the right, north up, one scale."""

    def __init__(self, north: np.ndarray, east: np.ndarray, box: tuple[float, float, float, float] = MAP_BOX):
        x, y, w, h = box
        n0, n1, e0, e1 = float(north.min()), float(north.max()), float(east.min()), float(east.max())
        span = max(n1 - n0, e1 - e0, 1.0) * 1.08
        self.scale = min(w, h) / span  # px per metre
        self.north_c, self.east_c = 0.5 * (n0 + n1), 0.5 * (e0 + e1)
        self.cx, self.cy = x + 0.5 * w, y + 0.5 * h
        self.box = box

    def px(self, north: np.ndarray, east: np.ndarray) -> np.ndarray:
        return np.stack([self.cx + (np.asarray(east) - self.east_c) * self.scale,
                         self.cy - (np.asarray(north) - self.north_c) * self.scale], axis=-1)

    def attrs(self) -> str:
        return (f'data-scale="{self.scale!r}" data-north-c="{self.north_c!r}" data-east-c="{self.east_c!r}" '
                f'data-cx="{self.cx!r}" data-cy="{self.cy!r}"')


class LogAxes:
    """(t, value) to panel pixels: time to the right, log10 of the value up."""

    def __init__(self, t1: float, lo: float, hi: float, box: tuple[float, float, float, float] = ERR_BOX):
        self.x, self.y, self.w, self.h = box
        self.t1 = max(t1, 1e-9)
        self.dec_lo, self.dec_hi = math.floor(math.log10(lo)), math.ceil(math.log10(hi))
        if self.dec_hi <= self.dec_lo:
            self.dec_hi = self.dec_lo + 1

    def px(self, t: np.ndarray, v: np.ndarray) -> np.ndarray:
        lv = np.log10(np.clip(np.asarray(v, dtype=float), 10.0 ** self.dec_lo, None))
        return np.stack([self.x + np.asarray(t) / self.t1 * self.w,
                         self.y + self.h - (lv - self.dec_lo) / (self.dec_hi - self.dec_lo) * self.h], axis=-1)

    def attrs(self) -> str:
        return (f'data-x="{self.x!r}" data-y="{self.y!r}" data-w="{self.w!r}" data-h="{self.h!r}" '
                f'data-t1="{self.t1!r}" data-log-lo="{self.dec_lo}" data-log-hi="{self.dec_hi}"')


def _event_label(ev: Event) -> str:
    who = "" if ev.ship is None else f" {ev.ship}"
    if ev.kind == "fault" and isinstance(ev.detail, dict):
        return f"{ev.detail.get('kind', 'fault')}{who}"
    return {"member_lost": "lost", "member_rejoined": "rejoined"}.get(ev.kind, ev.kind) + who


def run_svg(data: RunData) -> str:
    """The run's map and formation errors as SVG text."""
    sc = data.scenario
    ids = [sid for sid in sc.ship_ids if sid in data.ships and len(data.ships[sid].state_step)]
    if not ids:
        raise ValueError(f"{data.path}: no ship states recorded, nothing to draw")
    n_steps = max(int(data.ships[sid].state_step.max()) for sid in ids) + 1
    leader, _ = run_leader(sc, data.leader, n_steps)
    path = sc.build_path()
    errs = {sid: formation_error(sc, sid, data.ships[sid].state_step, data.ships[sid].eta, leader) for sid in ids}
    j_end = path.jet(float(leader[n_steps - 1]))
    slots = {sid: slot_position(path, sc.ship(sid).slot, float(leader[int(data.ships[sid].state_step[-1])]))
             for sid in ids}
    pts = np.concatenate([data.ships[sid].eta[:, :2] for sid in ids]
                         + [np.array(list(slots.values())), np.array([[j_end.x, j_end.y]])])
    pts = pts[np.isfinite(pts).all(axis=1)]
    axes = MapAxes(pts[:, 0], pts[:, 1])
    t_end = max(float(data.ships[sid].state_t[-1]) for sid in ids)
    # the composition error (pairs of members), where every ship has a state at every step, as the replay
    steps = np.arange(n_steps)
    comp = None
    if len(ids) > 1 and all(np.array_equal(data.ships[sid].state_step, steps) for sid in ids):
        comp = composition_error(sc, leader, {sid: data.ships[sid].eta[:, :2] for sid in ids}, steps, data.events)
    positive = np.concatenate([e[(e > 0) & np.isfinite(e)] for e in [*errs.values(), *([comp] if comp is not None
                                                                                       else [])]])
    lo = max(float(positive.min()), 1e-6) if len(positive) else 1e-6  # a floor of a micrometre
    hi = min(float(positive.max()), 1e12) if len(positive) else 0.0  # a diverged run still draws
    lax = LogAxes(max(t_end, sc.timing.dt), min(lo, SLOT_TOLERANCE / 2), max(hi, 2 * SLOT_TOLERANCE))
    strategy = ", path following" if sc.path_following else ""
    out: list[str] = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{WIDTH}" height="{HEIGHT}" '
        f'viewBox="0 0 {WIDTH} {HEIGHT}" font-family="sans-serif" font-size="12">',
        f'<rect width="{WIDTH}" height="{HEIGHT}" fill="white"/>',
        f'<text x="{WIDTH / 2}" y="24" text-anchor="middle" font-size="16">{_text(sc.name)}: '
        f'{len(ids)} ships, {t_end:g} s, {_text(sc.timing.mode)}{strategy}</text>',
    ]
    # -- the map ---------------------------------------------------------------------------------
    mx, my, mw, mh = MAP_BOX
    out.append(f'<clipPath id="map-clip"><rect x="{mx}" y="{my}" width="{mw}" height="{mh}"/></clipPath>')
    hull_px = HULL_LENGTH_M * axes.scale
    enlarged = max(1.0, MIN_HULL_PX / hull_px)  # to scale where that can be seen, else this much larger
    out.append(f'<g id="map" {axes.attrs()} data-hull-enlarged="{enlarged!r}">')
    out.append(f'<rect x="{mx}" y="{my}" width="{mw}" height="{mh}" fill="none" stroke="#999"/>')
    size_note = "to scale" if enlarged == 1.0 else f"at {enlarged:.1f}x scale"
    out.append(f'<text x="{mx + mw / 2}" y="{my - 8}" text-anchor="middle">map, north up, east right; '
               f'hulls every {HULL_EVERY_S:g} s {size_note}</text>')
    reach = float(np.hypot(*(np.array([s.slot for s in sc.ships]).T)).max()) + mw / axes.scale
    w_path = np.linspace(float(leader.min()) - reach, float(leader.max()) + reach, 2000)
    jet = path.jet(w_path)
    path_px = axes.px(jet.x, jet.y)
    out.append(f'<polyline id="path" clip-path="url(#map-clip)" fill="none" stroke="#888" stroke-dasharray="6 4" '
               f'points="{_points(path_px)}"/>')
    curves = [segments(path_px)]  # what a label must not cover: the path and every track
    every = max(1, int(round(HULL_EVERY_S / sc.timing.dt)))
    tracks: dict[int, np.ndarray] = {}
    for sid in ids:
        s = data.ships[sid]
        col = colour(sc.ship_ids.index(sid))
        keep = thin_stride(len(s.state_step))
        tracks[sid] = axes.px(s.eta[keep, 0], s.eta[keep, 1])
        curves.append(segments(tracks[sid]))
        out.append(f'<polyline id="track-{sid}" clip-path="url(#map-clip)" fill="none" stroke="{_rgb(col)}" '
                   f'stroke-width="1.5" points="{_points(tracks[sid])}"/>')
        rows = [*range(0, len(s.state_step) - 1, every), len(s.state_step) - 1]
        for hull, at in zip(hull_world(s.eta[rows], hull_outline(sc.ship(sid).model)), s.eta[rows], strict=True):
            # (east, -north) of each outline, to scale as the replay draws it, grown about the ship's position
            ne = np.c_[-hull[:, 1], hull[:, 0]]
            ne = at[:2] + enlarged * (ne - at[:2])
            out.append(f'<polygon class="hull hull-{sid}" clip-path="url(#map-clip)" fill="{_rgb(col)}" '
                       f'stroke="{_rgb(shade(col, 0.0))}" stroke-width="0.5" '
                       f'points="{_points(axes.px(ne[:, 0], ne[:, 1]))}"/>')
        slot = axes.px(*slots[sid])
        out.append(f'<circle id="slot-{sid}" cx="{slot[0]:.2f}" cy="{slot[1]:.2f}" r="5" fill="none" '
                   f'stroke="{_rgb(shade(col, 0.55))}" stroke-width="1.5"/>')
    for sid in ids:  # the start marks over every hull and track
        col = colour(sc.ship_ids.index(sid))
        start = axes.px(*data.ships[sid].eta[0, :2])
        out.append(f'<circle id="start-{sid}" cx="{start[0]:.2f}" cy="{start[1]:.2f}" r="{START_R:g}" fill="white" '
                   f'stroke="{_rgb(col)}" stroke-width="2"/>')
    lead = axes.px(j_end.x, j_end.y)
    out.append(f'<circle id="leader" cx="{lead[0]:.2f}" cy="{lead[1]:.2f}" r="3" fill="black"/>')
    quarter = mw / axes.scale / 4  # a scale bar of a round length, at most a quarter of the map
    bar = max(m * 10.0 ** math.floor(math.log10(quarter / m)) for m in (1.0, 2.0, 5.0))
    out.append(f'<line x1="{mx + 10}" y1="{my + mh - 12}" x2="{mx + 10 + bar * axes.scale:.2f}" '
               f'y2="{my + mh - 12}" stroke="black" stroke-width="2"/>')
    bar_label = f"{bar:g} m"
    out.append(f'<text x="{mx + 10}" y="{my + mh - 18}">{bar_label}</text>')
    # the labels: where they cover no curve, no mark (slot, start, ship at the end) and no other label
    segs = np.concatenate(curves)
    marks: list[Box] = [text_box(mx + 10, my + mh - 18, 12, bar_label),
                        (mx + 8, my + mh - 15, mx + 12 + bar * axes.scale, my + mh - 9)]
    for sid in ids:
        for c, r in ((axes.px(*slots[sid]), 5.0), (axes.px(*data.ships[sid].eta[-1, :2]), 0.5 * hull_px * enlarged),
                     (axes.px(*data.ships[sid].eta[0, :2]), max(START_R, 0.5 * hull_px * enlarged))):
            marks.append((c[0] - r - 1, c[1] - r - 1, c[0] + r + 1, c[1] + r + 1))
    marks.append((lead[0] - 4, lead[1] - 4, lead[0] + 4, lead[1] + 4))
    nearest = NearestTrack(tracks)
    for sid in ids:  # each ship's id beside its start, else beside its track's end, else along it
        name = f"ship {sid}"
        tr = tracks[sid]
        radii = (6.0, 9.0, 12.0, 16.0, 20.0, 26.0, 32.0, 40.0)
        places = around(*tr[0], radii) + around(*tr[-1], radii) + [
            q for f in np.arange(0.1, 0.95, 0.1) for q in around(*tr[int(f * (len(tr) - 1))], radii)]
        # first the places nearer its own track than any other: a label between two tracks names one
        x, y, anchor, b = label_spot(places, name, SHIP_FONT, MAP_BOX, marks, segs,
                                     prefer=lambda b, sid=sid: nearest.is_own(b, sid))
        marks.append(b)
        out.append(f'<text id="ship-label-{sid}" class="ship-label" x="{x:.2f}" y="{y:.2f}" text-anchor="{anchor}" '
                   f'fill="{_rgb(colour(sc.ship_ids.index(sid)))}" font-size="{SHIP_FONT:g}" '
                   f'clip-path="url(#map-clip)">{name}</text>')
    label = "virtual leader"
    places = around(*lead, radii=(8.0, 16.0, 28.0, 40.0, 60.0))
    spot = label_spot(places, label, 12, MAP_BOX, marks, segs)
    out.append(f'<text id="leader-label" x="{spot[0]:.2f}" y="{spot[1]:.2f}" '
               f'text-anchor="{spot[2]}" clip-path="url(#map-clip)">{label}</text>')
    # what the marks mean, under the map
    ly = my + mh + 20
    out.append(f'<g id="map-legend"><circle cx="{mx + 6}" cy="{ly - 4}" r="{START_R:g}" fill="white" stroke="#333" '
               f'stroke-width="2"/><text x="{mx + 16}" y="{ly}">start</text>'
               f'<circle cx="{mx + 66}" cy="{ly - 4}" r="5" fill="none" stroke="#999" stroke-width="1.5"/>'
               f'<text x="{mx + 76}" y="{ly}">slot at the end</text>'
               f'<circle cx="{mx + 186}" cy="{ly - 4}" r="3" fill="black"/>'
               f'<text x="{mx + 196}" y="{ly}">virtual leader at the end</text>'
               f'<line x1="{mx + 366}" y1="{ly - 4}" x2="{mx + 386}" y2="{ly - 4}" stroke="#888" '
               f'stroke-dasharray="6 4"/><text x="{mx + 392}" y="{ly}">path</text></g>')
    out.append('</g>')
    # -- the formation errors --------------------------------------------------------------------
    ex, ey, ew, eh = ERR_BOX
    out.append(f'<g id="errors" {lax.attrs()}>')
    out.append(f'<rect x="{ex}" y="{ey}" width="{ew}" height="{eh}" fill="none" stroke="#999"/>')
    out.append(f'<text x="{ex + ew / 2}" y="{ey - 8}" text-anchor="middle">formation error '
               '|R(χ₁)ᵀ(p − p₁) − ε_f| [m], log scale</text>')
    for d in range(lax.dec_lo, lax.dec_hi + 1):
        yy = lax.px(np.array([0.0]), np.array([10.0 ** d]))[0, 1]
        out.append(f'<line x1="{ex}" y1="{yy:.2f}" x2="{ex + ew}" y2="{yy:.2f}" stroke="#eee"/>')
        out.append(f'<text x="{ex - 6}" y="{yy + 4:.2f}" text-anchor="end">1e{d}</text>')
    step_t = 10.0 ** math.floor(math.log10(t_end / 2)) if t_end > 0 else 1.0
    for tt in np.arange(0.0, t_end + 1e-9, step_t * (2 if t_end / step_t > 10 else 1)):
        xx = lax.px(np.array([tt]), np.array([1.0]))[0, 0]
        out.append(f'<text x="{xx:.2f}" y="{ey + eh + 16}" text-anchor="middle">{tt:g}</text>')
    out.append(f'<text x="{ex + ew / 2}" y="{ey + eh + 34}" text-anchor="middle">time [s]</text>')
    # the curves first (drawn after the marks, over them), so that no label is put on one
    curve_px = {sid: lax.px(data.ships[sid].state_t[k], errs[sid][k]) for sid in ids
                for k in [thin_peaks(errs[sid])]}
    comp_px = None
    if comp is not None:
        keep = thin_peaks(comp)
        comp_px = lax.px(steps[keep] * sc.timing.dt, comp[keep])
    err_segs = np.concatenate([segments(c) for c in [*curve_px.values(), *([comp_px] if comp_px is not None
                                                                            else [])]])
    tol = lax.px(np.array([0.0]), np.array([SLOT_TOLERANCE]))[0, 1]
    tol_label = f"{SLOT_TOLERANCE:g} m: in its slot"
    tol_places = [(x, y, a) for y in (tol - 4, tol + 13) for x, a in ((ex + ew - 4, "end"), (ex + 4, "start"),
                                                                      (ex + ew / 2, "middle"))]
    tol_spot = free_spot(tol_places, tol_label, 12, ERR_BOX, [], err_segs) or (*tol_places[0], None)
    tol_box = text_box(tol_spot[0], tol_spot[1], 12, tol_label, tol_spot[2])
    out.append(f'<line id="tolerance" x1="{ex}" y1="{tol:.2f}" x2="{ex + ew}" y2="{tol:.2f}" stroke="#555" '
               f'stroke-dasharray="4 3"/><text id="tolerance-label" x="{tol_spot[0]:.2f}" y="{tol_spot[1]:.2f}" '
               f'text-anchor="{tol_spot[2]}">{tol_label}</text>')
    # the marks: events at one time share a line and a label ("kill 3, lost 3"), the labels stacked
    groups: dict[float, list[Event]] = {}
    for ev in [e for e in data.events if e.kind in EVENT_KINDS][:40]:
        groups.setdefault(ev.t, []).append(ev)
    times = sorted(groups)
    xs = [float(lax.px(np.array([t]), np.array([1.0]))[0, 0]) for t in times]
    labels = [", ".join(dict.fromkeys(_event_label(e) for e in groups[t])) for t in times]
    spots = place_event_labels(xs, labels, ERR_BOX, [tol_box], err_segs)
    for t, xx, label, (lx, ly, anchor) in zip(times, xs, labels, spots, strict=True):
        ships = {e.ship for e in groups[t]}
        (only,) = ships if len(ships) == 1 else (None,)
        col = _rgb(colour(sc.ship_ids.index(only))) if only in sc.ship_ids else "#555"
        out.append(f'<g class="event" data-t="{t!r}"><line x1="{xx:.2f}" y1="{ey}" x2="{xx:.2f}" '
                   f'y2="{ey + eh}" stroke="{col}" stroke-dasharray="2 3"/><text x="{lx:.2f}" y="{ly:.2f}" '
                   f'text-anchor="{anchor}" fill="{col}" font-size="{EVENT_FONT:g}">{_text(label)}</text></g>')
    for sid in ids:
        col = colour(sc.ship_ids.index(sid))
        out.append(f'<polyline id="error-{sid}" fill="none" stroke="{_rgb(col)}" stroke-width="1.5" '
                   f'points="{_points(curve_px[sid])}"/>')
    if comp_px is not None:
        out.append(f'<polyline id="composition" fill="none" stroke="black" stroke-width="1.2" '
                   f'stroke-dasharray="5 3" points="{_points(comp_px)}"/>')
        out.append(f'<text x="{ex + ew / 2}" y="{ey + eh + 74}" text-anchor="middle">dashed black: composition '
                   'error, max over pairs of members [m]</text>')
    sea = sea_panels(data, ids) if data.scenario.sea is not None else []
    legend = ids if len(ids) <= LEGEND_MAX else ids[:LEGEND_MAX - 1]
    named = names_models([sh.model for sh in sc.ships])
    per = ew / (LEGEND_MAX if not named else max(3, min(len(legend), LEGEND_MAX)))  # room for the hulls' names
    for i, sid in enumerate(legend):  # below the time axis, one row
        col = _rgb(colour(sc.ship_ids.index(sid)))
        lx, ly = ex + i * per, ey + eh + 56
        out.append(f'<line x1="{lx:.1f}" y1="{ly - 4}" x2="{lx + 16:.1f}" y2="{ly - 4}" stroke="{col}" '
                   f'stroke-width="2"/><text x="{lx + 20:.1f}" y="{ly}">'
                   f'ship {_text(ship_label(sid, sc.ship(sid).model, named))}</text>')
    if len(legend) < len(ids):
        out.append(f'<text x="{ex + (LEGEND_MAX - 1) * ew / LEGEND_MAX:.1f}" y="{ey + eh + 56}">'
                   f'+{len(ids) - len(legend)} more</text>')
    out.append('</g>')
    if sea:
        out.extend(sea)
        out[0] = out[0].replace(f'height="{HEIGHT}" viewBox="0 0 {WIDTH} {HEIGHT}"',
                                f'height="{HEIGHT + SEA_HEIGHT}" viewBox="0 0 {WIDTH} {HEIGHT + SEA_HEIGHT}"')
        out[1] = f'<rect width="{WIDTH}" height="{HEIGHT + SEA_HEIGHT}" fill="white"/>'
    out.append('</svg>')
    return "\n".join(out) + "\n"


class LinAxes:
    """(t, value) to panel pixels: time to the right, the value up, linearly."""

    def __init__(self, t1: float, lo: float, hi: float, box: tuple[float, float, float, float]):
        self.x, self.y, self.w, self.h = box
        self.t1 = max(t1, 1e-9)
        pad = 0.05 * max(hi - lo, 1e-6)
        self.lo, self.hi = lo - pad, hi + pad

    def px(self, t: np.ndarray, v: np.ndarray) -> np.ndarray:
        return np.stack([self.x + np.asarray(t) / self.t1 * self.w,
                         self.y + self.h - (np.asarray(v, dtype=float) - self.lo) / (self.hi - self.lo) * self.h],
                        axis=-1)

    def attrs(self) -> str:
        return (f'data-x="{self.x!r}" data-y="{self.y!r}" data-w="{self.w!r}" data-h="{self.h!r}" '
                f'data-t1="{self.t1!r}" data-lo="{self.lo!r}" data-hi="{self.hi!r}"')


SEA_HEIGHT = 250  # px added below the map and the errors for the sea panels
SEA_AXES = (("x", "north force b_x [N]"), ("y", "east force b_y [N]"), ("N", "yaw moment b_N [Nm]"))


def sea_panels(data: RunData, ids: list[int]) -> list[str]:
    """With a [sea]: per earth-fixed axis, each ship's estimate b_hat (solid) against the force the sea
    puts on it as the law's model sees it (the states' b_env, its trailing SEA_MEAN_S mean as the
    replay draws it: thin, lighter), against time. Only ships whose states and guidance carry both."""
    from logging_tools.replay import SEA_MEAN_S, SHADE, slow_sea

    sc = data.scenario
    ships = [sid for sid in ids if data.ships[sid].b_env is not None and "b_hat" in data.ships[sid].guidance]
    if not ships:
        return []
    t_end = max(float(data.ships[sid].state_t[-1]) for sid in ships)
    series = {}
    for sid in ships:
        s = data.ships[sid]
        _, slow_t, slow = slow_sea(s, sc.timing.dt)
        series[sid] = (slow_t, slow, s.guidance["t"], s.guidance["b_hat"])
    out = [f'<text x="{WIDTH / 2}" y="{HEIGHT + 12}" text-anchor="middle">the law\'s estimate b̂ (solid) against '
           f'the force the sea puts on each ship as its model sees it ({SEA_MEAN_S:g} s mean, thin), '
           'earth-fixed</text>']
    w = (WIDTH - 60 - 2 * 40 - 30) / 3
    for j, (axis, title) in enumerate(SEA_AXES):
        box = (60 + j * (w + 40), HEIGHT + 40, w, SEA_HEIGHT - 80)
        vals = np.concatenate([np.r_[sl[:, j], bh[:, j]] for _, sl, _, bh in series.values()])
        vals = vals[np.isfinite(vals)]
        lo, hi = (float(vals.min()), float(vals.max())) if len(vals) else (-1.0, 1.0)
        ax = LinAxes(t_end, lo, hi, box)
        x, y, bw, bh_ = box
        out.append(f'<g id="sea-{axis}" class="sea" {ax.attrs()}>')
        out.append(f'<rect x="{x}" y="{y}" width="{bw}" height="{bh_}" fill="none" stroke="#999"/>')
        out.append(f'<text x="{x + bw / 2}" y="{y - 8}" text-anchor="middle">{title}</text>')
        for v in (ax.lo + 0.05 * (ax.hi - ax.lo) / 1.1, 0.0, ax.hi - 0.05 * (ax.hi - ax.lo) / 1.1):
            if ax.lo <= v <= ax.hi and (v == 0.0 or abs(v) > 0.12 * (ax.hi - ax.lo)):  # no label over 0's
                yy = ax.px(np.array([0.0]), np.array([v]))[0, 1]
                out.append(f'<line x1="{x}" y1="{yy:.2f}" x2="{x + bw}" y2="{yy:.2f}" stroke="#eee"/>'
                           f'<text x="{x - 4}" y="{yy + 4:.2f}" text-anchor="end" font-size="10">{v:.2g}</text>')
        for tt in (0.0, t_end / 2, t_end):
            xx = ax.px(np.array([tt]), np.array([0.0]))[0, 0]
            out.append(f'<text x="{xx:.2f}" y="{y + bh_ + 14}" text-anchor="middle" font-size="10">{tt:.0f} s</text>')
        for sid in ships:
            col = colour(sc.ship_ids.index(sid))
            st, sl, gt, bh = series[sid]
            k, kg = thin_stride(len(st)), thin_stride(len(gt))
            out.append(f'<polyline class="sea-env sea-env-{sid}" fill="none" stroke="{_rgb(shade(col, SHADE["sea"]))}" '
                       f'stroke-width="0.8" points="{_points(ax.px(st[k], sl[k, j]))}"/>')
            out.append(f'<polyline class="sea-b-hat sea-b-hat-{sid}" fill="none" stroke="{_rgb(col)}" '
                       f'stroke-width="1.5" points="{_points(ax.px(gt[kg], bh[kg, j]))}"/>')
        out.append('</g>')
    return out


KINDS = ("state", "events", "leader")  # the channels the picture is drawn from (read_run(..., kinds=KINDS))


def write_figure(data: RunData, out: str | Path) -> Path:
    """Write the picture to `out`, whole or not at all; an earlier picture there is replaced, any other
    file refused (OutputError). Raises ValueError if there is nothing to draw."""
    return write_atomic(out, run_svg(data), replace=same_kind(b"<svg", b"<?xml"))


def figure_line(data: RunData, out: Path) -> str:
    """Write the run's picture; the line that says where it is (or why there is none)."""
    try:
        write_figure(data, out)
    except OutputError as exc:
        return f"no picture: {exc}"
    except Exception as exc:  # noqa: BLE001 - the run is over and reported; its picture must not fail it
        return f"no picture: {type(exc).__name__}: {exc}"
    return f"picture: {out} (map and formation errors; opens in any browser)"
