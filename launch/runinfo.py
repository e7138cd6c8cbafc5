"""Run naming, run directories and metadata shared by both engines (progress: launch.progress)."""

from __future__ import annotations

import importlib.metadata as md
import json
import platform
import time
from pathlib import Path

from fleet.scenario import Scenario
from plant.model import SHIP_MODELS


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for pkg in ("fleetsim", "eclipse-zenoh", "mcap", "msgspec", "numpy", "rerun-sdk"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = "absent"
    return out


def run_metadata(sc: Scenario, run: str, engine: str, mode: str, extra: dict | None = None) -> dict[str, str]:
    model = SHIP_MODELS[sc.ships[0].model]
    meta = {"run": run, "scenario": sc.name, "engine": engine, "mode": mode, "dt": repr(sc.timing.dt),
            "duration": repr(sc.timing.duration), "ship_model": model.name, "ship_model_source": model.source,
            "ships": json.dumps(sc.ship_ids), "fleetsim": versions()["fleetsim"],
            "versions": json.dumps(versions())}
    meta.update({k: str(v) for k, v in (extra or {}).items()})
    return meta


def new_run_dir(out: str | Path, name: str, run: str | None = None) -> tuple[str, Path]:
    """runs/<run>/ with a fresh run name (or the given one, suffixed if taken)."""
    if run is not None and (not run or any(c in run for c in "/*?$# ")):
        raise ValueError(f"run name {run!r} must be non-empty and free of / * ? $ # and spaces")
    base = run or f"{name}-{time.strftime('%Y%m%d-%H%M%S')}"
    run, i = base, 1
    while (Path(out) / run).exists():
        i += 1
        run = f"{base}-{i}"
    d = Path(out) / run
    d.mkdir(parents=True)
    return run, d


def node_counts(logs: Path) -> dict[str, dict]:
    """The COUNTS line each node prints as it leaves (its own count of what it published), by node.
    A node killed with SIGKILL has none."""
    out = {}
    for log in sorted(logs.glob("*.log")):
        for line in log.read_text(errors="replace").splitlines():
            if line.startswith("COUNTS "):
                try:
                    c = json.loads(line[len("COUNTS "):])
                except json.JSONDecodeError:
                    continue
                out[c.get("node", log.stem)] = c
    return out
