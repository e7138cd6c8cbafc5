"""A sweep as one SVG picture and a printed table of outcomes.

Left, the distribution of the runs' settle times (a run settles when its slowest ship is within the
0.1 m slot tolerance for good), with the runs that did not settle, diverged or failed as bars of
their own. Right, the map (north up, east right, one scale, as `fleet figure` draws it) of every
ship's initial position in every run, coloured by that ship's settle time; a ship that never
settled is a red cross, every ship of a diverged or failed run a black one. The path and the
initial slots of the base scenario are drawn for reference. `sweep_svg` is pure.
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np

from fleet.metrics import SLOT_TOLERANCE, slot_position
from fleet.sweep import STATUSES, Sweep
from logging_tools.figure import MapAxes, _rgb, _text, label_spot
from logging_tools.outputs import same_kind, write_atomic
from logging_tools.style import colour as series_colour

WIDTH, HEIGHT = 1140, 545
HIST_BOX = (60.0, 60.0, 460.0, 420.0)
MAP_BOX = (610.0, 60.0, 420.0, 420.0)
BAR_BOX = (1050.0, 60.0, 16.0, 420.0)  # the colour bar of the map
BINS = 24
MARK_FONT = 11.0  # px, the median and worst labels
# viridis at five stops: slow to settle is yellow, fast is dark
_STOPS = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], dtype=float)
STATUS_COLOURS = {"not_settled": (214, 39, 40), "diverged": (0, 0, 0), "failed": (127, 127, 127)}


def colourmap(u: float) -> tuple[int, int, int]:
    u = min(max(u, 0.0), 1.0) * (len(_STOPS) - 1)
    i = min(int(u), len(_STOPS) - 2)
    c = _STOPS[i] + (u - i) * (_STOPS[i + 1] - _STOPS[i])
    return int(round(c[0])), int(round(c[1])), int(round(c[2]))


def _f(cell: object) -> float | None:
    if cell is None or cell == "":
        return None
    return float(cell)  # type: ignore[arg-type]


def _nice_step(span: float, most: int = 8) -> float:
    raw = max(span, 1e-9) / most
    return min(m * 10.0 ** math.ceil(math.log10(raw / m)) for m in (1.0, 2.0, 5.0))


def sweep_svg(sweep: Sweep, rows: list[dict]) -> str:
    by_id = {int(r["run_id"]): r for r in rows}
    settle = np.array([_f(r["settle_s"]) for r in by_id.values() if r["status"] == "ok"], dtype=float)
    counts = {s: sum(1 for r in by_id.values() if r["status"] == s) for s in STATUSES}
    out: list[str] = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{WIDTH}" height="{HEIGHT}" '
        f'viewBox="0 0 {WIDTH} {HEIGHT}" font-family="sans-serif" font-size="12">',
        f'<rect width="{WIDTH}" height="{HEIGHT}" fill="white"/>',
        f'<text x="{WIDTH / 2}" y="24" text-anchor="middle" font-size="16">sweep {_text(sweep.spec.name)}: '
        f'{len(by_id)} of {len(sweep.runs)} runs, {counts["ok"]} settled '
        f'(all ships within {SLOT_TOLERANCE:g} m for good), {sweep.runs[0].scenario.timing.duration:g} s each</text>',
    ]
    # -- the distribution of settle times ---------------------------------------------------------
    hx, hy, hw, hh = HIST_BOX
    t_max = float(sweep.runs[0].scenario.timing.duration)
    lo_t = 0.0
    hi_t = float(settle.max()) * 1.05 if len(settle) else t_max
    edges = np.linspace(lo_t, max(hi_t, 1e-6), BINS + 1)
    hist = np.histogram(settle, bins=edges)[0] if len(settle) else np.zeros(BINS, dtype=int)
    extra = [(s, counts[s]) for s in STATUSES[1:] if counts[s]]
    n_top = max([int(hist.max()) if len(hist) else 0, *(c for _, c in extra), 1])
    n_max = n_top * 1.25  # room above the tallest bar for its count and the marks' labels
    plot_w = hw * (0.78 if extra else 1.0)
    out.append(f'<g id="settle-histogram" data-x="{hx!r}" data-y="{hy!r}" data-w="{plot_w!r}" data-h="{hh!r}" '
               f'data-t0="{edges[0]!r}" data-t1="{edges[-1]!r}" data-n-max="{n_max!r}">')
    out.append(f'<rect x="{hx}" y="{hy}" width="{hw}" height="{hh}" fill="none" stroke="#999"/>')
    out.append(f'<text x="{hx + hw / 2}" y="{hy - 8}" text-anchor="middle">settle time of each run '
               '(its slowest ship), runs per bin</text>')
    n_step = max(1.0, _nice_step(n_top, 6))
    for n in np.arange(0.0, n_top + 1e-9, n_step):
        yy = hy + hh - n / n_max * hh
        out.append(f'<line x1="{hx}" y1="{yy:.2f}" x2="{hx + hw}" y2="{yy:.2f}" stroke="#eee"/>')
        out.append(f'<text x="{hx - 6}" y="{yy + 4:.2f}" text-anchor="end">{n:g}</text>')
    bw = plot_w / BINS
    bar_boxes = []
    for i, n in enumerate(hist):
        if n:
            h = n / n_max * hh
            bar_boxes.append((hx + i * bw, hy + hh - h, hx + (i + 1) * bw - 1, hy + hh))
            out.append(f'<rect class="bin" data-n="{int(n)}" data-t0="{edges[i]!r}" data-t1="{edges[i + 1]!r}" '
                       f'x="{hx + i * bw:.2f}" y="{hy + hh - h:.2f}" width="{bw - 1:.2f}" height="{h:.2f}" '
                       'fill="rgb(70,110,160)"/>')
    t_step = _nice_step(edges[-1] - edges[0])
    for tt in np.arange(0.0, edges[-1] + 1e-9, t_step):
        xx = hx + (tt - edges[0]) / (edges[-1] - edges[0]) * plot_w
        out.append(f'<text x="{xx:.2f}" y="{hy + hh + 16}" text-anchor="middle">{tt:g}</text>')
    out.append(f'<text x="{hx + plot_w / 2}" y="{hy + hh + 34}" text-anchor="middle">settle time [s]</text>')
    if len(settle):
        # the median and worst lines, each label beside its line where it crosses neither line, no
        # bar and no other label (rows from the top of the panel, right of the line first)
        marks = [(label, float(np.percentile(settle, q))) for q, label in ((50, "median"), (100, "worst"))]
        xs = [hx + (v - edges[0]) / (edges[-1] - edges[0]) * plot_w for _, v in marks]
        lines = np.array([[xx, hy, xx, hy + hh] for xx in xs])
        taken = bar_boxes[:]
        for (label, v), xx in zip(marks, xs, strict=True):
            text = f"{label} {v:.1f} s"
            places = [(x, hy + 14 + 13 * r, a) for r in range(8) for x, a in ((xx + 4, "start"), (xx - 4, "end"))]
            spot = label_spot(places, text, MARK_FONT, (hx, hy, plot_w, hh), taken, lines)
            taken.append(spot[3])
            out.append(f'<line class="mark" data-t="{v!r}" x1="{xx:.2f}" y1="{hy}" x2="{xx:.2f}" y2="{hy + hh}" '
                       f'stroke="#333" stroke-dasharray="4 3"/><text class="mark-label" x="{spot[0]:.2f}" '
                       f'y="{spot[1]:.2f}" text-anchor="{spot[2]}" font-size="{MARK_FONT:g}">{text}</text>')
    if extra:
        gx = hx + plot_w + 8
        gw = (hw - plot_w - 16) / len(extra)
        out.append(f'<line x1="{hx + plot_w + 4:.2f}" y1="{hy}" x2="{hx + plot_w + 4:.2f}" y2="{hy + hh}" '
                   'stroke="#999"/>')
        for j, (s, c) in enumerate(extra):
            h = c / n_max * hh
            x0 = gx + j * gw
            out.append(f'<rect class="status-bar" data-status="{s}" data-n="{c}" x="{x0:.2f}" y="{hy + hh - h:.2f}" '
                       f'width="{gw - 4:.2f}" height="{h:.2f}" fill="{_rgb(STATUS_COLOURS[s])}"/>')
            out.append(f'<text x="{x0 + (gw - 4) / 2:.2f}" y="{hy + hh - h - 4:.2f}" text-anchor="middle">{c}</text>')
            out.append(f'<text x="{x0 + (gw - 4) / 2:.2f}" y="{hy + hh + 16}" text-anchor="middle" '
                       f'font-size="10">{s.replace("_", " ")}</text>')
    out.append('</g>')
    # -- the map of initial positions -------------------------------------------------------------
    base = sweep.base
    path = base.build_path()
    starts = []  # (north, east, ship settle or None, status)
    for run_id, r in sorted(by_id.items()):
        sc = sweep.runs[run_id].scenario
        for s in sc.ships:
            starts.append((s.eta0[0], s.eta0[1], _f(r.get(f"ship{s.id}_settle_s")), r["status"]))
    w0 = base.leader.varpi0
    slots = np.array([slot_position(path, s.slot, w0) for s in base.ships])
    pts = np.array([(n, e) for n, e, _, _ in starts] + [tuple(p) for p in slots])
    axes = MapAxes(pts[:, 0], pts[:, 1], MAP_BOX)
    mx, my, mw, mh = MAP_BOX
    out.append(f'<clipPath id="map-clip"><rect x="{mx}" y="{my}" width="{mw}" height="{mh}"/></clipPath>')
    out.append(f'<g id="starts" {axes.attrs()}>')
    out.append(f'<rect x="{mx}" y="{my}" width="{mw}" height="{mh}" fill="none" stroke="#999"/>')
    out.append(f'<text x="{mx + mw / 2}" y="{my - 8}" text-anchor="middle">every ship\'s start, coloured by its '
               'settle time (north up, east right)</text>')
    reach = mw / axes.scale
    ws = np.linspace(w0 - reach, w0 + reach, 1500)
    jet = path.jet(ws)
    pp = axes.px(jet.x, jet.y)
    out.append(f'<polyline id="path" clip-path="url(#map-clip)" fill="none" stroke="#888" stroke-dasharray="6 4" '
               f'points="{" ".join(f"{x:.2f},{y:.2f}" for x, y in pp)}"/>')
    settled = [x for _, _, x, st in starts if x is not None]
    s_hi = max(settled) if settled else 1.0
    s_lo = min(settled) if settled else 0.0
    span = max(s_hi - s_lo, 1e-9)
    for n, e, ts, _ in starts:
        x, y = axes.px(n, e)
        if ts is not None:
            out.append(f'<circle class="start" data-settle="{ts!r}" cx="{x:.2f}" cy="{y:.2f}" r="3" '
                       f'fill="{_rgb(colourmap((ts - s_lo) / span))}"/>')
    for n, e, ts, st in starts:  # failures on top
        if ts is None:
            x, y = axes.px(n, e)
            col = _rgb(STATUS_COLOURS["not_settled" if st == "not_settled" else st if st in STATUS_COLOURS
                                      else "failed"])
            out.append(f'<path class="failure" data-status="{st}" d="M{x - 4:.2f},{y - 4:.2f}L{x + 4:.2f},'
                       f'{y + 4:.2f}M{x - 4:.2f},{y + 4:.2f}L{x + 4:.2f},{y - 4:.2f}" stroke="{col}" '
                       'stroke-width="2"/>')
    for i, p in enumerate(slots):
        x, y = axes.px(*p)
        out.append(f'<circle class="slot" cx="{x:.2f}" cy="{y:.2f}" r="6" fill="none" stroke="black" '
                   f'stroke-width="1.5"/><text x="{x + 7:.2f}" y="{y - 5:.2f}" font-size="10">'
                   f'{base.ships[i].id}</text>')
    quarter = mw / axes.scale / 4
    bar = max(m * 10.0 ** math.floor(math.log10(quarter / m)) for m in (1.0, 2.0, 5.0))
    out.append(f'<line x1="{mx + 10}" y1="{my + mh - 12}" x2="{mx + 10 + bar * axes.scale:.2f}" '
               f'y2="{my + mh - 12}" stroke="black" stroke-width="2"/>')
    out.append(f'<text x="{mx + 10}" y="{my + mh - 18}">{bar:g} m</text>')
    out.append('</g>')
    # colour bar and legend
    bx, by, bw_, bh = BAR_BOX
    out.append(f'<g id="colour-bar" data-lo="{s_lo!r}" data-hi="{s_hi!r}">')
    for k in range(40):
        out.append(f'<rect x="{bx}" y="{by + bh - (k + 1) * bh / 40:.2f}" width="{bw_}" height="{bh / 40 + 0.5:.2f}" '
                   f'fill="{_rgb(colourmap((k + 0.5) / 40))}"/>')
    out.append(f'<text x="{bx + bw_ / 2}" y="{by - 8}" text-anchor="middle" font-size="11">settle</text>')
    out.append(f'<text x="{bx + bw_ + 4}" y="{by + 10}" font-size="11">{s_hi:.1f} s</text>')
    out.append(f'<text x="{bx + bw_ + 4}" y="{by + bh}" font-size="11">{s_lo:.1f} s</text>')
    out.append('</g>')
    ly = my + mh + 26
    out.append(f'<circle cx="{mx + 8}" cy="{ly - 4}" r="3" fill="{_rgb(colourmap(0.5))}"/>'
               f'<text x="{mx + 16}" y="{ly}">a ship\'s start (settled)</text>')
    out.append(f'<circle cx="{mx + 168}" cy="{ly - 4}" r="6" fill="none" stroke="black" stroke-width="1.5"/>'
               f'<text x="{mx + 178}" y="{ly}">slot N at t = 0</text>')
    for j, (s, label) in enumerate((("not_settled", "ship never settled"),
                                    ("diverged", "run diverged/failed"))):
        x, y = mx + 8 + j * 168, ly + 18
        out.append(f'<path d="M{x - 4},{y - 8}L{x + 4},{y}M{x - 4},{y}L{x + 4},{y - 8}" '
                   f'stroke="{_rgb(STATUS_COLOURS[s])}" stroke-width="2"/><text x="{x + 8}" y="{y}">{label}</text>')
    out.append('</svg>')
    return "\n".join(out) + "\n"


def varies_sea(sweep: Sweep) -> bool:
    """A sea study: every grid axis sets fields of `[sea]` or `[sensors]` (its figure: the settled
    formation error against them)."""
    def fields(ax: object) -> list[str]:
        return [ax.field] if isinstance(ax.field, str) else list(ax.field)  # type: ignore[attr-defined]
    return bool(sweep.spec.grid) and all(f.startswith(("sea.", "sensors.")) for ax in sweep.spec.grid
                                         for f in fields(ax))


def sweep_figure_line(sweep: Sweep, rows: list[dict], out: Path) -> str:
    """Write the sweep's picture; the line saying where it is (or why there is none)."""
    if not rows:
        return "no picture: no run finished"
    sea = not sweep.varies_faults and varies_sea(sweep)
    try:
        svg = fault_study_svg(sweep, rows) if sweep.varies_faults else settled_svg(sweep, rows) if sea \
            else sweep_svg(sweep, rows)
        write_atomic(out, svg, replace=same_kind(b"<svg", b"<?xml"))
    except Exception as exc:  # noqa: BLE001 - the results are written; the picture must not fail the sweep
        return f"no picture: {type(exc).__name__}: {exc}"
    what = "the fault's effects over the time it lands" if sweep.varies_faults \
        else "the settled formation error against the sea and the sensors" if sea \
        else "settle-time distribution and initial positions"
    return f"picture: {out} ({what}; opens in any browser)"


SETTLED_W, SETTLED_H = 760, 520
SETTLED_BOX = (80.0, 110.0, 620.0, 330.0)


def settled_svg(sweep: Sweep, rows: list[dict]) -> str:
    """The settled formation error's 95th percentile (the worst ship's, over the last half of each
    run: `settled_p95_m`) against the last grid axis, one colour per value of the others; every run
    a dot (data-run, data-x, data-y), each grid point's median joined by a line; log-log where the
    values allow (a zero noise sits at the left edge, marked "0"). Runs that diverged are crosses
    along the top."""
    from fleet.sweep import grid_point_of

    axes = sweep.spec.grid
    last = axes[-1]
    others = list(itertools.product(*(ax.values for ax in axes[:-1])))  # [()] with one axis
    n_last = len(last.values)

    def xval(v: object) -> float:
        return float(v[0] if isinstance(v, list) else v)  # type: ignore[arg-type, index]

    xs = [xval(v) for v in last.values]
    pos = sorted(x for x in xs if x > 0)
    by_id = {int(r["run_id"]): r for r in rows}
    ys = [v for r in by_id.values() if (v := _f(r.get("settled_p95_m"))) is not None and v > 0]
    y_lo, y_hi = (min(ys), max(ys)) if ys else (1e-3, 1.0)
    y_lo, y_hi = 10 ** math.floor(math.log10(y_lo)), 10 ** math.ceil(math.log10(y_hi) + 1e-12)
    x_lo = math.log10(pos[0]) - 0.5 if pos else -1.0
    x_hi = math.log10(pos[-1]) + 0.15 if pos else 1.0
    bx, by, bw, bh = SETTLED_BOX

    def px(x: float, y: float) -> tuple[float, float]:
        lx = math.log10(x) if x > 0 else x_lo + 0.15
        return (bx + (lx - x_lo) / (x_hi - x_lo) * bw,
                by + bh - (math.log10(max(y, y_lo)) - math.log10(y_lo)) / (math.log10(y_hi) - math.log10(y_lo)) * bh)

    xname = last.name or (last.field if isinstance(last.field, str) else " = ".join(last.field))
    diverged = [r for r in by_id.values() if r["status"] not in ("ok", "not_settled")]
    out = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{SETTLED_W}" height="{SETTLED_H}" '
        f'viewBox="0 0 {SETTLED_W} {SETTLED_H}" font-family="sans-serif" font-size="12">',
        f'<rect width="{SETTLED_W}" height="{SETTLED_H}" fill="white"/>',
        f'<text x="{SETTLED_W / 2}" y="24" text-anchor="middle" font-size="15">{_text(sweep.spec.name)}: settled '
        f'formation error p95 (worst ship, last half of {sweep.runs[0].scenario.timing.duration:g} s), '
        f'{len(by_id)} of {len(sweep.runs)} runs</text>',
        f'<text x="{SETTLED_W / 2}" y="44" text-anchor="middle" fill="#444">{_text(sweep.spec.description)}</text>',
        f'<rect x="{bx}" y="{by}" width="{bw}" height="{bh}" fill="none" stroke="#999"/>',
    ]
    e = math.log10(y_lo)
    while e <= math.log10(y_hi) + 1e-9:
        _, yp = px(1.0, 10 ** e)
        out.append(f'<line x1="{bx}" y1="{yp:.2f}" x2="{bx + bw}" y2="{yp:.2f}" stroke="#eee"/>'
                   f'<text x="{bx - 6}" y="{yp + 4:.2f}" text-anchor="end">{10 ** e:g}</text>')
        e += 1
    for x in xs:
        xp, _ = px(x, y_lo)
        out.append(f'<line x1="{xp:.2f}" y1="{by}" x2="{xp:.2f}" y2="{by + bh}" stroke="#f2f2f2"/>'
                   f'<text x="{xp:.2f}" y="{by + bh + 16}" text-anchor="middle">{x:g}</text>')
    out.append(f'<text x="{bx + bw / 2}" y="{by + bh + 36}" text-anchor="middle">{_text(xname)}</text>')
    out.append(f'<text x="{bx - 52}" y="{by + bh / 2}" text-anchor="middle" '
               f'transform="rotate(-90 {bx - 52} {by + bh / 2})">settled p95 [m]</text>')
    for j, other in enumerate(others):
        col = _rgb(series_colour(j))
        label = ", ".join(f"{ax.name or ax.field} {_grid_value(v)}" for ax, v in zip(axes[:-1], other, strict=True))
        if label:
            lx, ly = bx + 10 + 310 * (j % 2), 58 + 14 * (j // 2)  # two to a row
            out.append(f'<circle cx="{lx}" cy="{ly}" r="4" fill="{col}"/>'
                       f'<text x="{lx + 9}" y="{ly + 4}">{_text(label)}</text>')
        med = []
        for i, x in enumerate(xs):
            g = j * n_last + i
            vals = []
            for run_id, r in sorted(by_id.items()):
                y = _f(r.get("settled_p95_m"))
                if grid_point_of(sweep, r) != g or y is None:
                    continue
                vals.append(y)
                xp, yp = px(x, y)
                out.append(f'<circle class="run" data-run="{run_id}" data-x="{x!r}" data-y="{y!r}" cx="{xp:.2f}" '
                           f'cy="{yp:.2f}" r="3.5" fill="{col}" fill-opacity="0.7"/>')
            if vals:
                med.append(px(x, float(np.median(vals))))
        if len(med) > 1:
            out.append(f'<polyline class="median" data-series="{j}" points="'
                       + " ".join(f"{a:.2f},{b:.2f}" for a, b in med) + f'" fill="none" stroke="{col}"/>')
    for r in diverged:
        g = grid_point_of(sweep, r)
        xp, _ = px(xs[g % n_last], y_hi)
        out.append(f'<path class="diverged" data-run="{r["run_id"]}" d="M{xp - 4:.2f},{by + 2:.2f}L{xp + 4:.2f},'
                   f'{by + 10:.2f}M{xp - 4:.2f},{by + 10:.2f}L{xp + 4:.2f},{by + 2:.2f}" stroke="black" '
                   f'stroke-width="2"/>')
    if diverged:
        out.append(f'<text x="{bx + 6}" y="{by + 22}" font-size="10">x: diverged or failed '
                   f'({len(diverged)} runs)</text>')
    out.append('</svg>')
    return "\n".join(out) + "\n"


def _s(v: object) -> str:
    return "-" if v is None else f"{float(v):.2f} s"  # type: ignore[arg-type]


def _grid_value(v: object) -> str:
    """A grid value for the table: a number as %g, a list of equal numbers as `3 x 1.5`."""
    if isinstance(v, float | int) and not isinstance(v, bool):
        return f"{v:g}"
    if isinstance(v, list) and v and all(isinstance(x, float | int) for x in v):
        return f"{len(v)} x {v[0]:g}" if len(set(v)) == 1 else "[" + ", ".join(f"{x:g}" for x in v) + "]"
    return str(v)


def format_outcomes(sweep: Sweep, summary: dict) -> str:
    """The table `fleet sweep` prints: outcomes by status, settle times, and per grid point."""
    counts = summary["counts"]
    total = max(summary["done"], 1)
    lines = [f"{'outcome':<12} {'runs':>6} {'share':>7}", "-" * 27]
    for s in STATUSES:
        lines.append(f"{s:<12} {counts[s]:>6} {100 * counts[s] / total:>6.1f} %")
    st = summary["settle_s"]
    if st["max"] is not None:
        lines.append(f"settle time of the settled runs: min {_s(st['min'])}, median {_s(st['p50'])}, "
                     f"p90 {_s(st['p90'])}, worst {_s(st['max'])} (run {st['worst_run']})")
    bad = summary["not_ok"]
    if bad:
        shown = ", ".join(f"{b['run_id']} ({b['status']})" for b in bad[:12])
        lines.append(f"runs not ok: {shown}{f' and {len(bad) - 12} more' if len(bad) > 12 else ''} "
                     "(summary.json lists them with their values)")
    if "grid" in summary:
        cols = sweep.grid_columns
        shown = [[_grid_value(p[c]) for c in cols] for p in summary["grid"]]
        wid = [min(24, max(len(c), 8, *(len(v[i]) for v in shown))) for i, c in enumerate(cols)]
        head = "  ".join(f"{c[:w]:>{w}}" for c, w in zip(cols, wid, strict=True)) \
            + f"  {'ok/runs':>8}  {'settle p50':>10}  {'settle max':>10}" \
            + "".join(f"  {h:>8}" for h in ("max |X|", "max |Y|", "max |N|"))
        sea = varies_sea(sweep)  # a sea or sensor study: the settled formation error too
        head += "  settled p95 p50" if sea else ""
        lines += ["", head, "-" * len(head)]
        for p, v in zip(summary["grid"], shown, strict=True):
            vals = "  ".join(f"{x[:w]:>{w}}" for x, w in zip(v, wid, strict=True))
            tau = p["max_abs_tau"]
            taus = "  ".join("-".rjust(8) if tau[a] is None else f"{tau[a]:>6.3g} {'Nm' if a == 'N' else 'N '}"
                             for a in "XYN")
            q = p.get("settled_p95_p50_m")
            lines.append(f"{vals}  {p['ok']:>3}/{p['runs']:<4}  {_s(p['settle_p50_s']):>10}  "
                         f"{_s(p['settle_max_s']):>10}  {taus}"
                         + ((f"  {q:>13.3g} m" if q is not None else f"  {'-':>15}") if sea else ""))
    if "fault_study" in summary:
        lines += ["", *format_fault_study(sweep, summary["fault_study"])]
    return "\n".join(lines)


def _q(d: dict, unit: str, fmt: str = ".2f") -> str:
    if d["p50"] is None:
        return "-"
    return f"{d['p50']:{fmt}} / {d['max']:{fmt}} {unit}"


def format_fault_study(sweep: Sweep, study: list[dict]) -> list[str]:
    """Per grid point: median / worst of each fault-study column, and the runs never whole again."""
    head = (f"{'':<22} {'runs':>5}  {'noticed after':>16}  {'whole again after':>20}  {'unfaulted max err':>18}  "
            f"{'composition max':>16}  {'leader speed min':>17}")
    lines = ["fault study (median / worst over the runs):", head, "-" * len(head)]
    for g, e in enumerate(study):
        never = e["whole_again_s"]["none"]
        whole = _q(e["whole_again_s"], "s", ".1f") + (f" ({never} never)" if never else "")
        lo = e["leader_speed_min_m_s"]
        speed = "-" if lo["min"] is None else f"{lo['p50']:.3f} / {lo['min']:.3f} m/s"
        lines.append(f"{_series_label(sweep, g)[:22]:<22} {e['runs']:>5}  {_q(e['notice_s'], 's'):>16}  "
                     f"{whole:>20}  {_q(e['unfaulted_max_error_m'], 'm', '.3f'):>18}  "
                     f"{_q(e['composition_error_max_m'], 'm', '.3f'):>16}  {speed:>17}")
    return lines


# -- a fault study --------------------------------------------------------------------------------------

FAULT_W, FAULT_H = 1140, 790
FAULT_PANELS = (  # (column, id, title, unit)
    ("whole_again_s", "whole-again", "time until the formation is whole again", "s"),
    ("unfaulted_max_error_m", "unfaulted-error", "largest formation error of the unfaulted members", "m"),
    ("composition_error_max_m", "composition-error", "largest composition error (the shape, of the members)", "m"),
    ("leader_speed_min_m_s", "leader-speed", "the leader's lowest speed", "m/s"),
)
FAULT_BOXES = ((70.0, 110.0, 440.0, 250.0), (640.0, 110.0, 440.0, 250.0), (70.0, 480.0, 440.0, 250.0),
               (640.0, 480.0, 440.0, 250.0))


def _series_label(sweep: Sweep, g: int) -> str:
    if not sweep.spec.grid:
        return "all runs"
    point = list(itertools.product(*(ax.values for ax in sweep.spec.grid)))[g]
    return ", ".join(f"{_grid_value(v).replace('_', ' ')}" for v in point)


def _range(vals: list[float]) -> tuple[float, float]:
    if not vals:
        return 0.0, 1.0
    lo, hi = min(vals), max(vals)
    lo = min(lo, 0.0)
    pad = 0.05 * (hi - lo) if hi > lo else max(abs(hi), 1.0) * 0.1
    return lo, hi + pad


def fault_study_svg(sweep: Sweep, rows: list[dict]) -> str:
    """Four panels over the time the run's first fault lands on (`fault_t_s`), one colour per grid
    point: the time until the formation is whole again (runs never whole again as crosses on top),
    the largest error of the unfaulted members, the largest composition error, and the leader's
    lowest speed; the title says how many runs and how long a loss took to notice. Every point is
    a row's value (data-run, data-x, data-y)."""
    from fleet.sweep import grid_point_of

    by_id = {int(r["run_id"]): r for r in rows}
    done = {i: r for i, r in by_id.items() if r["status"] in ("ok", "not_settled")}
    n_points = max(1, math.prod(len(ax.values) for ax in sweep.spec.grid))
    colours = [series_colour(g) for g in range(n_points)]
    notice = [v for r in done.values() if (v := _f(r.get("notice_s"))) is not None]
    xs = [v for r in done.values() if (v := _f(r.get("fault_t_s"))) is not None]
    x_lo, x_hi = (min(xs), max(xs)) if xs else (0.0, 1.0)
    if x_hi <= x_lo:
        x_lo, x_hi = x_lo - 1.0, x_hi + 1.0
    pad = 0.03 * (x_hi - x_lo)
    x_lo, x_hi = x_lo - pad, x_hi + pad
    if not notice:
        said = "no loss noticed (no member_lost event)"
    elif min(notice) == max(notice):
        said = f"every loss noticed after {notice[0]:.2f} s"
    else:
        said = f"a loss noticed after {min(notice):.2f} to {max(notice):.2f} s"
    bad = len(by_id) - len(done)
    out: list[str] = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{FAULT_W}" height="{FAULT_H}" '
        f'viewBox="0 0 {FAULT_W} {FAULT_H}" font-family="sans-serif" font-size="12">',
        f'<rect width="{FAULT_W}" height="{FAULT_H}" fill="white"/>',
        f'<text x="{FAULT_W / 2}" y="24" text-anchor="middle" font-size="16">fault study {_text(sweep.spec.name)}: '
        f'{len(done)} of {len(sweep.runs)} runs{f" ({bad} diverged or failed, not shown)" if bad else ""}, '
        f'{sweep.runs[0].scenario.timing.duration:g} s each; {said}</text>',
        f'<text x="{FAULT_W / 2}" y="44" text-anchor="middle" font-size="12" fill="#444">'
        f'{_text(sweep.spec.description)}</text>',
    ]
    for g in range(n_points):  # the legend
        lx = 70 + g * 300
        mine = [r for r in done.values() if grid_point_of(sweep, r) == g]
        out.append(f'<circle cx="{lx}" cy="62" r="4" fill="{_rgb(colours[g])}"/><text x="{lx + 9}" y="66">'
                   f'{_text(_series_label(sweep, g))} ({len(mine)} runs)</text>')
    for (col, gid, title, unit), (bx, by, bw, bh) in zip(FAULT_PANELS, FAULT_BOXES, strict=True):
        vals = [v for r in done.values() if (v := _f(r.get(col))) is not None]
        never = [r for r in done.values() if _f(r.get(col)) is None and _f(r.get("fault_t_s")) is not None]
        y_lo, y_hi = _range(vals)
        if col == "whole_again_s" and never:
            y_hi = max(y_hi, 1.0) * 1.08  # room on top for the runs never whole again
        out.append(f'<g id="{gid}" data-column="{col}" data-x="{bx!r}" data-y="{by!r}" data-w="{bw!r}" '
                   f'data-h="{bh!r}" data-x0="{x_lo!r}" data-x1="{x_hi!r}" data-y0="{y_lo!r}" data-y1="{y_hi!r}">')
        out.append(f'<rect x="{bx}" y="{by}" width="{bw}" height="{bh}" fill="none" stroke="#999"/>')
        out.append(f'<text x="{bx + bw / 2}" y="{by - 8}" text-anchor="middle">{title} [{unit}]</text>')

        def px(x: float, y: float, bx: float = bx, by: float = by, bw: float = bw, bh: float = bh,
               y_lo: float = y_lo, y_hi: float = y_hi) -> tuple[float, float]:
            return bx + (x - x_lo) / (x_hi - x_lo) * bw, by + bh - (y - y_lo) / (y_hi - y_lo) * bh

        for yy in np.arange(y_lo, y_hi + 1e-12, _nice_step(y_hi - y_lo, 5)):
            _, yp = px(x_lo, float(yy))
            out.append(f'<line x1="{bx}" y1="{yp:.2f}" x2="{bx + bw}" y2="{yp:.2f}" stroke="#eee"/>'
                       f'<text x="{bx - 6}" y="{yp + 4:.2f}" text-anchor="end">{yy:.3g}</text>')
        step = _nice_step(x_hi - x_lo, 8)
        for xx in np.arange(math.ceil(x_lo / step) * step, x_hi + 1e-9, step):
            xp, _ = px(float(xx), y_lo)
            out.append(f'<text x="{xp:.2f}" y="{by + bh + 16}" text-anchor="middle">{xx:g}</text>')
        out.append(f'<text x="{bx + bw / 2}" y="{by + bh + 34}" text-anchor="middle">time the fault lands [s]</text>')
        dots: list[tuple[float, float, float, float]] = []  # each run's dot as a box, for the labels to avoid
        for run_id, r in sorted(done.items()):
            x, y = _f(r.get("fault_t_s")), _f(r.get(col))
            if x is None:
                continue
            c = _rgb(colours[grid_point_of(sweep, r)])
            if y is None:
                if col != "whole_again_s":
                    continue
                xp, yp = px(x, y_hi)
                yp += 6
                dots.append((xp - 4, yp - 4, xp + 4, yp + 4))
                out.append(f'<path class="never" data-run="{run_id}" data-x="{x!r}" d="M{xp - 4:.2f},{yp - 4:.2f}'
                           f'L{xp + 4:.2f},{yp + 4:.2f}M{xp - 4:.2f},{yp + 4:.2f}L{xp + 4:.2f},{yp - 4:.2f}" '
                           f'stroke="{c}" stroke-width="2"/>')
                continue
            xp, yp = px(x, y)
            dots.append((xp - 3, yp - 3, xp + 3, yp + 3))
            out.append(f'<circle class="run" data-run="{run_id}" data-x="{x!r}" data-y="{y!r}" cx="{xp:.2f}" '
                       f'cy="{yp:.2f}" r="3" fill="{c}" fill-opacity="0.75"/>')
        medians = []
        for g in range(n_points):
            ys = [v for r in done.values() if grid_point_of(sweep, r) == g and (v := _f(r.get(col))) is not None]
            if ys:
                medians.append((g, float(np.percentile(np.array(ys), 50))))
        lines = np.array([[bx, px(x_lo, m)[1], bx + bw, px(x_lo, m)[1]] for _, m in medians]).reshape(-1, 4)
        taken = dots[:]
        for g, med in medians:  # each series' median, a dashed line, its label beside it on no dot or line
            _, yp = px(x_lo, med)
            text = f"median {med:.3g} {unit}"
            places = [(x, yp + dy, a) for dy in (-4.0, 14.0, -17.0, 27.0) for x, a in ((bx + bw - 4, "end"),
                                                                                      (bx + 4, "start"))]
            spot = label_spot(places, text, 10.0, (bx, by, bw, bh), taken, lines)
            taken.append(spot[3])
            out.append(f'<line class="median" data-series="{g}" data-y="{med!r}" x1="{bx}" y1="{yp:.2f}" '
                       f'x2="{bx + bw}" y2="{yp:.2f}" stroke="{_rgb(colours[g])}" stroke-dasharray="5 4"/>'
                       f'<text class="median-label" data-series="{g}" x="{spot[0]:.2f}" y="{spot[1]:.2f}" '
                       f'text-anchor="{spot[2]}" font-size="10" fill="{_rgb(colours[g])}">{text}</text>')
        if col == "whole_again_s" and never:
            out.append(f'<text x="{bx + 4}" y="{by + 12}" font-size="10">x: never whole again '
                       f'({len(never)} runs)</text>')
        out.append('</g>')
    out.append('</svg>')
    return "\n".join(out) + "\n"
