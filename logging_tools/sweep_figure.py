"""A sweep as one SVG picture and a printed table of outcomes.

Left, the distribution of the runs' settle times (a run settles when its slowest ship is within the
0.1 m slot tolerance for good), with the runs that did not settle, diverged or failed as bars of
their own. Right, the map (north up, east right, one scale, as `fleet figure` draws it) of every
ship's initial position in every run, coloured by that ship's settle time; a ship that never
settled is a red cross, every ship of a diverged or failed run a black one. The path and the
initial slots of the base scenario are drawn for reference. `sweep_svg` is pure.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from fleet.metrics import SLOT_TOLERANCE, slot_position
from fleet.sweep import STATUSES, Sweep
from logging_tools.figure import MapAxes, _rgb, _text, label_spot
from logging_tools.outputs import same_kind, write_atomic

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


def sweep_figure_line(sweep: Sweep, rows: list[dict], out: Path) -> str:
    """Write the sweep's picture; the line saying where it is (or why there is none)."""
    if not rows:
        return "no picture: no run finished"
    try:
        write_atomic(out, sweep_svg(sweep, rows), replace=same_kind(b"<svg", b"<?xml"))
    except Exception as exc:  # noqa: BLE001 - the results are written; the picture must not fail the sweep
        return f"no picture: {type(exc).__name__}: {exc}"
    return f"picture: {out} (settle-time distribution and initial positions; opens in any browser)"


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
        lines += ["", head, "-" * len(head)]
        for p, v in zip(summary["grid"], shown, strict=True):
            vals = "  ".join(f"{x[:w]:>{w}}" for x, w in zip(v, wid, strict=True))
            tau = p["max_abs_tau"]
            taus = "  ".join("-".rjust(8) if tau[a] is None else f"{tau[a]:>6.3g} {'Nm' if a == 'N' else 'N '}"
                             for a in "XYN")
            lines.append(f"{vals}  {p['ok']:>3}/{p['runs']:<4}  {_s(p['settle_p50_s']):>10}  "
                         f"{_s(p['settle_max_s']):>10}  {taus}")
    return "\n".join(lines)
