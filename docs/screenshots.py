#!/usr/bin/env python3
"""Render the README's screenshots of the Rerun replay with Rerun's own viewer, headless.

    .venv/bin/python docs/screenshots.py [--case-study RUN.mcap] [--fault RUN.mcap] [--out docs]

Without a run given it makes one: the case study with the in-process engine, and
scenarios/fault_kill_restart.toml with the distributed engine (its kill and restart act on real
processes), both into a temporary directory. Each run is replayed (`fleet replay`) to a .rrd, opened
in a viewer spawned headless (`rerun.experimental.ViewerClient`), the cursor set on `sim_time`, and
the whole window shot; each shot's recording is made with the tabs it shows in front (SHOTS).
The viewer needs a graphics adapter: a GPU or Mesa's lavapipe (Debian: mesa-vulkan-drivers).
"""

from __future__ import annotations

import argparse
import io
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from logging_tools.mcap_io import read_run  # noqa: E402
from logging_tools.replay import APP_ID, blueprint, log_run  # noqa: E402

# (file name, which run, simulation time of the cursor, the tab in front in each tab group:
# formation error, law, disturbance/thrust; see logging_tools.replay.blueprint)
SHOTS = [
    ("replay_case_study.png", "case_study", 200.0, (0, 0, 0)),
    ("replay_fault.png", "fault", 75.0, (0, 4, 1)),
]
WIDTH = 1600  # px, the longest side of each PNG


def fleet(*args: str) -> None:
    exe = Path(sys.executable).with_name("fleet")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "launch.cli"]
    subprocess.run([*cmd, *args], cwd=ROOT, check=True, stdout=subprocess.DEVNULL)


def make_run(kind: str, tmp: Path) -> Path:
    out = tmp / kind
    if kind == "case_study":
        fleet("run", "scenarios/paper.toml", "--engine", "inprocess", "--out", str(out), "--quiet")
    else:
        fleet("run", "scenarios/fault_kill_restart.toml", "--out", str(out), "--quiet")
    (d,) = [p for p in out.iterdir() if p.is_dir()]
    return d / "run.mcap"


def small_png(png: bytes) -> bytes:
    """The PNG with a palette of 256 colours when Pillow is there (a UI shot loses nothing visible)."""
    try:
        from PIL import Image
    except ImportError:
        return png
    img = Image.open(io.BytesIO(png)).convert("RGB").quantize(256, method=Image.Quantize.FASTOCTREE)
    buf = io.BytesIO()
    img.save(buf, "PNG", optimize=True)
    return buf.getvalue()


def replay_with_tabs(mcap: Path, rrd: Path, tabs: tuple[int, int, int]) -> Path:
    """`fleet replay`'s recording, its layout with the given tabs in front."""
    import rerun as rr

    data = read_run(mcap, quiet=True)
    rec = rr.RecordingStream(APP_ID, recording_id=data.metadata.get("fleetsim", {}).get("run", mcap.parent.name))
    rec.save(str(rrd), default_blueprint=blueprint(data.scenario.timing.duration, tabs))
    log_run(rec, data)
    rec.flush()
    rec.disconnect()
    return rrd


def shoot(rrd: Path, png_path: Path, t: float, port: int) -> None:
    """One PNG of the whole window, the cursor at simulation time t (a fresh viewer: a viewer keeps
    the first layout it saw for the app, and each shot has its own)."""
    import rerun.experimental as rrx

    exe = Path(sys.executable).with_name("rerun")  # the viewer beside this interpreter
    client = rrx.ViewerClient.spawn(headless=True, hide_welcome_screen=True, port=port,
                                    executable_path=str(exe) if exe.exists() else None)
    try:
        client.open(str(rrd.resolve()))
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            st = client.get_state()
            if not st.loading and st.recordings and st.recordings[0].timelines:
                break
            time.sleep(0.5)
        client.set_time("sim_time", duration=t, play_state="paused")
        time.sleep(3.0)
        png_path.write_bytes(small_png(client.take_screenshot(max_size=WIDTH)))
    finally:
        client.quit()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--case-study", type=Path, help="a recorded run of scenarios/paper.toml (default: run one)")
    ap.add_argument("--fault", type=Path, help="a recorded run of scenarios/fault_kill_restart.toml (default: run one)")
    ap.add_argument("--out", type=Path, default=ROOT / "docs", help="where the PNGs go (default: docs/)")
    ap.add_argument("--port", type=int, default=9877, help="the headless viewer's port")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        runs = {"case_study": a.case_study or make_run("case_study", Path(tmp)),
                "fault": a.fault or make_run("fault", Path(tmp))}
        for name, kind, t, tabs in SHOTS:
            rrd = replay_with_tabs(runs[kind], Path(tmp) / f"{name}.rrd", tabs)
            shoot(rrd, a.out / name, t, a.port)
            print(f"wrote {a.out / name} ({(a.out / name).stat().st_size // 1024} KiB)")


if __name__ == "__main__":
    main()
