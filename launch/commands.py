"""The commands fleetsim tells a person to run, as they can be run from here: `fleet` and Rerun's
viewer are looked for beside the running interpreter first (a virtual environment's bin/, which need
not be on PATH), then on PATH."""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path


def beside_interpreter(name: str) -> Path | None:
    """bin/<name> next to the running Python (not resolved: a venv's python is a symlink), if it is there."""
    p = Path(sys.executable).parent / name
    return p if p.is_file() and os.access(p, os.X_OK) else None


def executable(name: str) -> str | None:
    """The program to start: beside the interpreter, else on PATH, else None."""
    p = beside_interpreter(name)
    return str(p) if p is not None else shutil.which(name)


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


def rerun_viewer() -> str | None:
    """Rerun's viewer program, for `rerun.spawn(executable_path=...)`."""
    return executable("rerun")


def replay_hint(mcap: Path) -> str:
    """The line that tells how to look at a run, with a command that works from here."""
    return f"replay it: {shown('fleet')} replay {mcap}"
