"""The commands fleetsim tells a person to run, written so they run from here: `fleet` and Rerun's
viewer as found beside the running interpreter (logging_tools.viewer)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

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
