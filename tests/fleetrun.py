"""Test helper: run `fleet run` as a user would, in a subprocess, and find its run directory."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def fleet(*args: str, timeout: float = 600, check: bool = True) -> subprocess.CompletedProcess:
    p = subprocess.run([sys.executable, "-m", "launch.cli", *args], capture_output=True, text=True, cwd=ROOT,
                       timeout=timeout)
    if check and p.returncode != 0:
        raise AssertionError(f"fleet {' '.join(args)} failed ({p.returncode}):\n{p.stdout}\n{p.stderr}")
    return p


def inprocess_bytes(sc, run: str, steps: int | None = None) -> dict[str, list[bytes]]:
    """Every message the in-process engine produces for a run, by key, in order."""
    from launch.inprocess import run_inprocess

    sent: dict[str, list[bytes]] = {}
    run_inprocess(sc, run, lambda k, b, ns: sent.setdefault(k, []).append(b), steps=steps, progress=False)
    return sent


def assert_same_bytes(mcap: Path, sent: dict[str, list[bytes]], run: str, ships, kinds=("state", "cmd", "guidance")):
    """The recorded messages of these ships and kinds equal the in-process engine's, byte for byte."""
    from logging_tools.mcap_io import raw_messages

    got = raw_messages(mcap)
    for sid in ships:
        for kind in kinds:
            key = f"fleet/{run}/ship/{sid}/{kind}"
            assert got.get(key) == sent[key], key
    return got


def run_dir(out: Path) -> Path:
    (d,) = [p for p in Path(out).iterdir() if p.is_dir()]
    return d


def summary(d: Path) -> dict:
    return json.loads((d / "summary.json").read_text())


def node_counts(d: Path) -> dict[str, dict]:
    """The COUNTS line each node prints when it leaves (its own count of what it published)."""
    out = {}
    for log in (d / "logs").glob("*.log"):
        for line in log.read_text().splitlines():
            if line.startswith("COUNTS "):
                c = json.loads(line[len("COUNTS "):])
                out[c["node"]] = c
    return out
