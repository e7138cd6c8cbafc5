"""What a run ends with, for both engines: its summary.json, the report, and the commands fleetsim
tells a person to run next, written so they run from here (`fleet` and Rerun's viewer as found
beside the running interpreter, logging_tools.viewer)."""

from __future__ import annotations

import json
import os
import shutil
import sys
from pathlib import Path

from launch import exitcodes
from logging_tools.mcap_io import RunData
from logging_tools.viewer import beside_interpreter


def shown(name: str) -> str:
    """How to write the command in a hint: relative to the working directory where shorter
    (`.venv/bin/fleet`), the bare name where the one on PATH is this one or none is found."""
    p = beside_interpreter(name)
    if p is None or shutil.which(name) == str(p):
        return name
    try:
        rel = os.path.relpath(p)
    except ValueError:  # another drive
        return str(p)
    return rel if len(rel) < len(str(p)) else str(p)


def replay_hint(mcap: Path) -> str:
    """The line that tells how to look at a run, with a command that works from here."""
    return f"replay it: {shown('fleet')} replay {mcap}"


def summary_json(summary: dict) -> str:
    """summary.json's text, and `fleet report --json`'s: NaN is not JSON (a summary holds None instead)."""
    return json.dumps(summary, indent=2, allow_nan=False)


def end_of_run(summary: dict, data: RunData, rdir: Path, mcap: Path, wall_line: str) -> int:
    """summary.json written whole or not at all (exit code OUTPUT_FAILED if it cannot be), then the
    report, the wall-time line, the picture and how to replay the run."""
    from logging_tools.figure import figure_line
    from logging_tools.outputs import OutputError, always, write_atomic
    from logging_tools.report import format_report

    rc = 0
    try:
        write_atomic(rdir / "summary.json", summary_json(summary), replace=always)
    except OutputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        rc = exitcodes.OUTPUT_FAILED
    print(format_report(summary))
    print(wall_line)
    print(figure_line(data, rdir / "run.svg"))
    print(replay_hint(mcap))
    return rc
