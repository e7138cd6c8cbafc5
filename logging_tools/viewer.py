"""Programs beside the running interpreter: a virtual environment's bin/ (which need not be on PATH)
first, then PATH. Rerun's viewer is found this way for `--spawn` and the live view."""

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


def rerun_viewer() -> str | None:
    """Rerun's viewer program, for `rerun.spawn(executable_path=...)`."""
    return executable("rerun")
