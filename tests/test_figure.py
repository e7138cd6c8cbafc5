"""The run's picture (SVG): what it draws, read back as numbers, equals what the run did."""

import subprocess
import sys
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from fleetrun import ROOT, fleet, paper_scenario, run_dir

from fleet.metrics import formation_error, leader_track
from launch import exitcodes
from logging_tools.figure import KINDS, MAP_BOX, MAX_POINTS, figure_line, run_svg, thin_peaks
from logging_tools.mcap_io import read_run
from logging_tools.style import colour

SVG = "{http://www.w3.org/2000/svg}"


def _points(el: ET.Element) -> np.ndarray:
    return np.array([[float(v) for v in p.split(",")] for p in el.get("points").split()])


def _by_id(root: ET.Element) -> dict[str, ET.Element]:
    return {el.get("id"): el for el in root.iter() if el.get("id")}


@pytest.fixture(scope="module")
def lockstep_fig_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("figdist")
    p = fleet("run", "--duration", "5", "--out", str(out), "--quiet")
    return run_dir(out), p


@pytest.fixture(scope="module")
def case_study_figure(paper_run):
    sc, res, mcap, _ = paper_run
    data = read_run(mcap)
    return sc, res, data, ET.fromstring(run_svg(data))


def test_the_error_curves_are_the_formation_errors_on_a_log_scale(case_study_figure):
    """Each ship's curve, mapped back through the panel's own axes, is its formation error computed
    independently from the engine's states, at the times drawn; its peak and its last value are there."""
    sc, res, _, root = case_study_figure
    ids = _by_id(root)
    ax = {k: float(ids["errors"].get(f"data-{k}")) for k in ("x", "y", "w", "h", "t1", "log-lo", "log-hi")}
    leader = leader_track(sc, len(res.steps))
    for i, sid in enumerate(sc.ship_ids):
        err = formation_error(sc, sid, res.steps, res.eta[:, i], leader)
        el = ids[f"error-{sid}"]
        assert el.get("stroke") == "rgb({},{},{})".format(*colour(i))
        px = _points(el)
        assert 100 < len(px) <= MAX_POINTS + 2  # thinned, not the 20001 samples
        t = (px[:, 0] - ax["x"]) / ax["w"] * ax["t1"]
        k = np.rint(t / sc.timing.dt).astype(int)
        half_px = 0.005 * ax["t1"] / ax["w"]  # the file writes pixels to 0.01
        assert np.abs(t - k * sc.timing.dt).max() <= half_px + 1e-9 < sc.timing.dt / 2  # on recorded steps
        log_drawn = ax["log-lo"] + (ax["y"] + ax["h"] - px[:, 1]) / ax["h"] * (ax["log-hi"] - ax["log-lo"])
        assert np.abs(log_drawn - np.log10(err[k])).max() < 1e-3  # to the 0.01 px the file writes
        assert k[-1] == len(err) - 1 and np.isclose(10 ** log_drawn.max(), err.max(), rtol=1e-3)
        # no bump is cut off: between two drawn vertices the error never exceeds both of them
        for a, b in zip(k[:-1], k[1:], strict=True):
            if b > a + 1:
                assert err[a + 1:b].max() <= max(err[a], err[b]), (sid, a, b)
    tol = ids["tolerance"]
    assert float(tol.get("y1")) == pytest.approx(ax["y"] + ax["h"] * (1 - (-1 - ax["log-lo"]) /
                                                                       (ax["log-hi"] - ax["log-lo"])), abs=0.01)


def test_the_map_is_north_up_east_right_and_the_tracks_are_the_states(case_study_figure):
    sc, res, _, root = case_study_figure
    ids = _by_id(root)
    m = {k: float(ids["map"].get(f"data-{k}")) for k in ("scale", "north-c", "east-c", "cx", "cy")}
    for i, sid in enumerate(sc.ship_ids):
        px = _points(ids[f"track-{sid}"])
        east = m["east-c"] + (px[:, 0] - m["cx"]) / m["scale"]
        north = m["north-c"] - (px[:, 1] - m["cy"]) / m["scale"]
        for j in (0, -1):  # first and last vertex: the start and the end of the run
            assert north[j] == pytest.approx(res.eta[j, i, 0], abs=0.01 / m["scale"] + 1e-9)
            assert east[j] == pytest.approx(res.eta[j, i, 1], abs=0.01 / m["scale"] + 1e-9)
        # north up, east right, seen without the panel's formulas: the drawn displacement from start
        # to end has the sign of the eastward and of minus the northward displacement
        d_north, d_east = res.eta[-1, i, 0] - res.eta[0, i, 0], res.eta[-1, i, 1] - res.eta[0, i, 1]
        assert np.sign(px[-1, 0] - px[0, 0]) == np.sign(d_east) != 0
        assert np.sign(px[-1, 1] - px[0, 1]) == -np.sign(d_north) != 0
    hulls = [el for el in root.iter(f"{SVG}polygon") if "hull-1" in el.get("class", "")]
    assert len(hulls) == 200 // 20 + 1  # every 20 s and at the end


def test_thinning_keeps_every_peak():
    rng = np.random.default_rng(1)
    y = rng.exponential(size=20000)
    y[12345] = 100.0
    keep = thin_peaks(y, 1000)
    assert len(keep) <= 1002 and keep[0] == 0 and keep[-1] == len(y) - 1
    assert 12345 in keep
    # every stretch's maximum is kept
    for s in range(0, len(y), 20):
        assert y[keep[(keep >= s) & (keep < s + 20)]].max() == y[s:s + 20].max()


def test_fleet_run_draws_its_picture_with_the_fault_marked(tmp_path):
    fault = '[[faults]]\nkind = "thrust_limit"\nship = 3\nt = 20.0\nlimit = [0.02, 5.0, 5.0]\n'
    f = paper_scenario(tmp_path, 40.0, fault)
    out = fleet("run", f, "--engine", "inprocess", "--out", str(tmp_path / "runs"), "--quiet").stdout
    d = run_dir(tmp_path / "runs")
    assert f"picture: {d / 'run.svg'}" in out
    root = ET.parse(d / "run.svg").getroot()
    marks = [el for el in root.iter(f"{SVG}g") if el.get("class") == "event"]
    assert [(float(g.get("data-t")), "".join(g.itertext())) for g in marks] == [(20.0, "thrust_limit 3")]
    # `fleet figure` draws the same picture from the file
    fleet("figure", str(d / "run.mcap"), "-o", str(tmp_path / "again.svg"))
    assert (tmp_path / "again.svg").read_text() == (d / "run.svg").read_text()


def test_figure_of_a_bad_file_is_a_clear_error(tmp_path):
    bad = tmp_path / "not.mcap"
    bad.write_bytes(b"hello")
    p = subprocess.run([sys.executable, "-m", "launch.cli", "figure", str(bad)], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == exitcodes.BAD_INPUT
    assert "not an MCAP file" in p.stderr and "Traceback" not in p.stderr
    assert not (tmp_path / "not.svg").exists()


def test_a_distributed_run_draws_the_same_picture_as_its_file(lockstep_fig_run):
    d, p = lockstep_fig_run
    assert f"picture: {d / 'run.svg'}" in p.stdout
    assert (d / "run.svg").read_text() == run_svg(read_run(d / "run.mcap"))


def test_the_picture_needs_only_the_channels_it_reads(case_study_figure, paper_run):
    """`fleet figure` decodes only states and events (KINDS): the same picture, every topic still
    counted, nothing else decoded."""
    full = case_study_figure[2]
    part = read_run(paper_run[2], kinds=KINDS)
    assert run_svg(part) == run_svg(full)
    assert part.counts == full.counts and part.events == full.events
    assert all(len(s.tau) == 0 and not s.guidance for s in part.ships.values())
    assert all(np.array_equal(part.ships[i].eta, full.ships[i].eta) for i in full.ships)


def test_a_short_run_with_an_odd_name_still_draws_a_whole_valid_picture(tmp_path):
    """20 s: nobody is in their slot yet, and the final slots and the leader lie ahead of the
    tracks (names follow the naming rule, so no control character or markup reaches the picture).
    The tolerance is still on the error axis, every mark lies inside the map, and the file is valid XML."""
    f = paper_scenario(tmp_path, 20.0, name="odd-name.v2_")
    fleet("run", f, "--engine", "inprocess", "--out", str(tmp_path / "runs"), "--run-name", "odd", "--quiet")
    root = ET.parse(run_dir(tmp_path / "runs") / "run.svg").getroot()  # parses: valid XML
    ids = _by_id(root)
    ax = {k: float(ids["errors"].get(f"data-{k}")) for k in ("y", "h", "log-lo", "log-hi")}
    assert ax["log-lo"] <= -1 < ax["log-hi"]
    y_tol = float(ids["tolerance"].get("y1"))
    assert ax["y"] < y_tol < ax["y"] + ax["h"]
    x0, y0, w, h = MAP_BOX
    for key in ("leader", "slot-1", "slot-2", "slot-3", "start-1", "start-2", "start-3"):
        cx, cy = float(ids[key].get("cx")), float(ids[key].get("cy"))
        assert x0 <= cx <= x0 + w and y0 <= cy <= y0 + h, key
    title = "".join(next(root.iter(f"{SVG}text")).itertext())
    assert title.startswith("odd-name.v2_: 3 ships")


def test_a_picture_that_cannot_be_written_does_not_fail_the_run(case_study_figure, tmp_path):
    _, _, data, _ = case_study_figure
    line = figure_line(data, tmp_path / "no such dir" / "run.svg")
    assert line.startswith("no picture: ") and line.endswith("run.svg: cannot write there: No such file or directory")


# -- labels: read back as boxes, none over another, none off its panel ----------------------------

TEXT_EM = 0.64  # width per character, in font sizes: at least DejaVu Sans's (checked below where it is installed)


def _text_boxes(root: ET.Element) -> list[tuple[str, tuple[float, float, float, float]]]:
    """(text, box) of every <text>, the box estimated from its position, font size, anchor and length
    (ascent 0.8, descent 0.25 font sizes about the baseline)."""
    out = []
    size0 = float(root.get("font-size", "12"))

    def walk(el: ET.Element, size: float) -> None:
        size = float(el.get("font-size", size))
        if el.tag == f"{SVG}text":
            text = "".join(el.itertext())
            x, y = float(el.get("x")), float(el.get("y"))
            w = TEXT_EM * size * len(text)
            x0 = {"start": x, "middle": x - w / 2, "end": x - w}[el.get("text-anchor", "start")]
            out.append((text, (x0, y - 0.8 * size, x0 + w, y + 0.25 * size)))
        for ch in el:
            walk(ch, size)

    walk(root, size0)
    return out


def _assert_labels_readable(root: ET.Element) -> None:
    boxes = _text_boxes(root)
    W, H = float(root.get("width")), float(root.get("height"))
    for i, (ta, a) in enumerate(boxes):
        assert 0 <= a[0] and a[2] <= W and 0 <= a[1] and a[3] <= H, (ta, a)
        for tb, b in boxes[i + 1:]:
            assert not (a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]), (ta, a, tb, b)
    ids = _by_id(root)
    err = {k: float(ids["errors"].get(f"data-{k}")) for k in ("x", "y", "w", "h")}
    for g in root.iter(f"{SVG}g"):
        if g.get("class") == "event":  # every mark's label inside the error panel
            ((t, (x0, y0, x1, y1)),) = _text_boxes(g)
            assert err["x"] <= x0 and x1 <= err["x"] + err["w"] and err["y"] <= y0 and y1 <= err["y"] + err["h"], t
    x, y, w, h = MAP_BOX
    ((_, (x0, y0, x1, y1)),) = _text_boxes(ids["leader-label"])
    assert x <= x0 and x1 <= x + w and y <= y0 and y1 <= y + h
    for key in [k for k in ids if k.startswith("slot-")]:  # the leader's label covers no slot circle
        cx, cy, r = (float(ids[key].get(a)) for a in ("cx", "cy", "r"))
        assert not (x0 < cx + r and cx - r < x1 and y0 < cy + r and cy - r < y1), key


def test_the_text_width_estimate_bounds_the_real_font():
    """The tests' box estimate is no narrower than DejaVu Sans (what rsvg and browsers here draw
    sans-serif with) for the labels the picture writes."""
    from pathlib import Path

    font = Path("/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf")
    if not font.exists():
        pytest.skip("DejaVu Sans not installed")
    from PIL import ImageFont

    f = ImageFont.truetype(str(font), 110)
    for text in ("kill 3, lost 3", "restart 3, rejoined 3", "virtual leader", "0.1 m: in its slot",
                 "thrust_limit 3, disturbance", "ship 10", "1e-6", "200", "freeze 2, lost 2"):
        assert f.getlength(text) <= TEXT_EM * 110 * len(text), text


def test_crowded_marks_stack_and_stay_in_the_panel(tmp_path):
    """Faults close together and one at the very end (in-process: thrust limits and disturbances):
    every label is inside the error panel and none covers another or any other text."""
    faults = "".join(f'[[faults]]\nkind = "thrust_limit"\nship = {s}\nt = {t}\nlimit = [5.0, 5.0, 5.0]\n\n'
                     for s, t in ((1, 10.0), (2, 10.5), (3, 11.0), (1, 39.9)))
    faults += '[[faults]]\nkind = "disturbance"\nt = 10.2\nmagnitude = 0.5\nfrom_deg = 90.0\n'
    f = paper_scenario(tmp_path, 40.0, faults, name="crowded")
    fleet("run", f, "--engine", "inprocess", "--out", str(tmp_path / "runs"), "--quiet")
    root = ET.parse(run_dir(tmp_path / "runs") / "run.svg").getroot()
    marks = [(float(g.get("data-t")), "".join(g.itertext())) for g in root.iter(f"{SVG}g") if g.get("class") == "event"]
    assert [m[1] for m in marks] == ["thrust_limit 1", "disturbance", "thrust_limit 2", "thrust_limit 3",
                                     "thrust_limit 1"]
    assert [m[0] for m in marks] == pytest.approx([10.0, 10.2, 10.5, 11.0, 39.9], abs=1e-9)  # the plant's t
    _assert_labels_readable(root)


@pytest.mark.timeout(400)
def test_a_kill_and_restart_are_labelled_readably(tmp_path):
    """The issue's picture: a kill and the loss it causes at one time, a restart and the rejoin at
    another, the restart near the end of the run (its label must turn left to stay on the plot)."""
    faults = ('[[faults]]\nkind = "kill"\nship = 3\nt = 4.0\n\n'
              '[[faults]]\nkind = "restart"\nship = 3\nt = 11.0\n')
    f = paper_scenario(tmp_path, 12.0, faults, name="killfig")
    fleet("run", f, "--out", str(tmp_path / "runs"), "--quiet", timeout=300)
    root = ET.parse(run_dir(tmp_path / "runs") / "run.svg").getroot()
    marks = [(float(g.get("data-t")), "".join(g.itertext())) for g in root.iter(f"{SVG}g") if g.get("class") == "event"]
    assert [m[1] for m in marks] == ["kill 3, lost 3", "restart 3, rejoined 3"]
    assert [m[0] for m in marks] == pytest.approx([4.0, 11.0], abs=1e-9)
    _assert_labels_readable(root)
    restart = [g for g in root.iter(f"{SVG}g") if g.get("class") == "event"][1]
    assert restart.find(f"{SVG}text").get("text-anchor") == "end"  # turned left at the right edge


# -- the map: hulls one can see, each ship named beside its track, starts marked, labels off the curves --

def _segments(el: ET.Element) -> np.ndarray:
    p = _points(el)
    return np.c_[p[:-1], p[1:]]


def _box_meets_segment(box, segs: np.ndarray) -> bool:
    """Whether a segment passes through the box: sampled along each segment finely (an independent
    check of the picture's clipping test), and segments wholly outside the box's span skipped."""
    x0, y0, x1, y1 = box
    near = ~((np.maximum(segs[:, 0], segs[:, 2]) < x0) | (np.minimum(segs[:, 0], segs[:, 2]) > x1) |
             (np.maximum(segs[:, 1], segs[:, 3]) < y0) | (np.minimum(segs[:, 1], segs[:, 3]) > y1))
    for sx, sy, ex, ey in segs[near]:
        u = np.linspace(0.0, 1.0, int(np.hypot(ex - sx, ey - sy) * 4) + 2)
        x, y = sx + u * (ex - sx), sy + u * (ey - sy)
        if np.any((x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)):
            return True
    return False


def test_hulls_are_to_scale_or_enlarged_to_a_visible_size_and_the_title_says_which(case_study_figure):
    sc, res, _, root = case_study_figure
    ids = _by_id(root)
    scale = float(ids["map"].get("data-scale"))
    k = float(ids["map"].get("data-hull-enlarged"))
    from logging_tools.style import HULL

    to_scale = (HULL[:, 0].max() - HULL[:, 0].min()) * scale  # the outline's length in pixels
    diagonal = max(np.hypot(*(a - b)) for a in HULL for b in HULL)  # bow tip to a stern corner, m
    hulls = [el for el in root.iter(f"{SVG}polygon") if "hull-1" in el.get("class", "")]
    for el in hulls:
        p = _points(el)
        length = max(np.hypot(*(a - b)) for a in p for b in p)  # bow tip to a stern corner, nearly the length
        assert 14.0 <= length  # visible: at least 14 px from bow to stern
        assert length == pytest.approx(k * diagonal * scale, rel=1e-3)
    assert k == pytest.approx(max(1.0, 18.0 / to_scale))
    title = "".join(t for el in ids["map"].iter(f"{SVG}text") for t in el.itertext() if "hulls" in t)
    assert title.endswith(f"at {k:.1f}x scale" if k > 1.0 else "to scale"), title
    # each hull is centred on the ship's position: the first on where it started
    m = {q: float(ids["map"].get(f"data-{q}")) for q in ("scale", "north-c", "east-c", "cx", "cy")}
    first = _points(hulls[0])[:5].mean(axis=0)  # the outline's vertices less the closing one
    east = m["east-c"] + (first[0] - m["cx"]) / m["scale"]
    north = m["north-c"] - (first[1] - m["cy"]) / m["scale"]
    assert np.hypot(north - res.eta[0, 0, 0], east - res.eta[0, 0, 1]) < 0.3 * k  # within the hull


def test_every_ship_is_named_beside_its_own_track_and_its_start_is_marked(case_study_figure):
    sc, res, _, root = case_study_figure
    ids = _by_id(root)
    for i, sid in enumerate(sc.ship_ids):
        label = ids[f"ship-label-{sid}"]
        assert "".join(label.itertext()) == f"ship {sid}"
        assert label.get("fill") == "rgb({},{},{})".format(*colour(i))
        ((_, box),) = _text_boxes(label)
        cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
        own = _points(ids[f"track-{sid}"])
        near = {s: float(np.hypot(*(_points(ids[f"track-{s}"]) - (cx, cy)).T).min()) for s in sc.ship_ids}
        start = ids[f"start-{sid}"]
        sx, sy = float(start.get("cx")), float(start.get("cy"))
        to_start = np.hypot(max(box[0] - sx, 0, sx - box[2]), max(box[1] - sy, 0, sy - box[3]))
        # beside its own track: nearer it than any other, or at its own start mark (within a label's
        # height of the mark's edge)
        at_start = to_start - float(start.get("r")) < 12
        assert near[sid] < 45 and (near[sid] == min(near.values()) or at_start), (near, to_start)
        assert (sx, sy) == pytest.approx(tuple(own[0]), abs=0.02)
        assert start.get("fill") == "white" and float(start.get("r")) >= 4  # over the hull, seen
    legend = "".join(ids["map-legend"].itertext())
    assert "start" in legend and "slot at the end" in legend and "virtual leader" in legend


def _assert_no_label_on_a_curve(root: ET.Element) -> None:
    ids = _by_id(root)
    curves = np.concatenate([_segments(el) for el in root.iter(f"{SVG}polyline")
                             if el.get("id", "").startswith(("track-", "path"))])
    labels = [el for el in root.iter(f"{SVG}text") if el.get("class") == "ship-label"] + [ids["leader-label"]]
    for el in labels:
        ((text, box),) = _text_boxes(el)
        assert not _box_meets_segment(box, curves), text
    errs = np.concatenate([_segments(el) for el in root.iter(f"{SVG}polyline")
                           if el.get("id", "").startswith(("error-", "composition"))])
    ((text, box),) = _text_boxes(ids["tolerance-label"])
    assert not _box_meets_segment(box, errs), text


def test_no_map_label_lies_on_a_track_or_the_path(case_study_figure):
    _assert_no_label_on_a_curve(case_study_figure[3])
    _assert_labels_readable(case_study_figure[3])


@pytest.mark.timeout(200)
def test_labels_avoid_the_curves_of_a_short_run_too(tmp_path):
    """20 s: the tracks are short and close together, the error curves high and crossing the
    tolerance; still no label on a curve, none over another."""
    f = paper_scenario(tmp_path, 20.0, name="short")
    fleet("run", f, "--engine", "inprocess", "--out", str(tmp_path / "runs"), "--quiet")
    root = ET.parse(run_dir(tmp_path / "runs") / "run.svg").getroot()
    _assert_no_label_on_a_curve(root)
    _assert_labels_readable(root)


# -- the sweep picture: the median and worst labels off their lines and the bars ------------------

def test_sweep_mark_labels_cross_no_mark_line_and_no_bar():
    from fleet.sweep import load_sweep
    from logging_tools.sweep_figure import sweep_svg

    sweep = load_sweep(ROOT / "scenarios" / "sweeps" / "random_starts.toml")
    ids = [s.id for s in sweep.base.ships]
    # settle times crowded at the top end: the median and the worst a few pixels apart, tall bars beside them
    rng = np.random.default_rng(3)
    times = np.r_[rng.uniform(180.0, 190.0, 150), 191.0]
    rows = [{"run_id": str(i), "status": "ok", "settle_s": f"{t:.3f}",
             **{f"ship{sid}_settle_s": f"{t:.3f}" for sid in ids}} for i, t in enumerate(times)]
    root = ET.fromstring(sweep_svg(sweep, rows))
    hist = next(g for g in root.iter(f"{SVG}g") if g.get("id") == "settle-histogram")
    lines = [el for el in hist.iter(f"{SVG}line") if el.get("class") == "mark"]
    assert len(lines) == 2
    segs = np.array([[float(el.get(a)) for a in ("x1", "y1", "x2", "y2")] for el in lines])
    bars = [(float(r.get("x")), float(r.get("y")), float(r.get("x")) + float(r.get("width")),
             float(r.get("y")) + float(r.get("height"))) for r in hist.iter(f"{SVG}rect") if r.get("class") == "bin"]
    labels = [el for el in hist.iter(f"{SVG}text") if el.get("class") == "mark-label"]
    assert ["".join(el.itertext()).split()[0] for el in labels] == ["median", "worst"]
    boxes = [_text_boxes(el)[0] for el in labels]
    x, y, w, h = (float(hist.get(f"data-{k}")) for k in ("x", "y", "w", "h"))
    for text, b in boxes:
        assert not _box_meets_segment((b[0] - 1, b[1], b[2] + 1, b[3]), segs), text  # off both lines
        assert not any(b[0] < r[2] and r[0] < b[2] and b[1] < r[3] and r[1] < b[3] for r in bars), text
        assert x <= b[0] and b[2] <= x + w and y <= b[1] and b[3] <= y + h, text
    (_, a), (_, b) = boxes
    assert not (a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3])
