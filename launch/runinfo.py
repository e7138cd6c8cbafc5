"""Run naming, run directories and metadata shared by both engines (progress: launch.progress)."""

from __future__ import annotations

import importlib.metadata as md
import json
import platform
import time
from pathlib import Path
from typing import TYPE_CHECKING

from fleet import topics
from fleet.model import SHIP_MODELS
from fleet.scenario import Scenario
from fleet.validation import name_problem

if TYPE_CHECKING:
    from logging_tools.mcap_io import RunData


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
            "versions": json.dumps(versions()), topics.LEADER_EVENTS_META: topics.LEADER_EVENTS}
    if len({s.model for s in sc.ships}) > 1 or any(s.controller or s.gains for s in sc.ships) \
            or any(sc.controller_kind(s.id) != "guided" for s in sc.ships):
        # a fleet of more than one hull or law: each ship's (a Cybership II fleet's metadata as it was)
        meta["ship_models"] = json.dumps({str(s.id): SHIP_MODELS[s.model].name for s in sc.ships})
        meta["controllers"] = json.dumps({str(s.id): sc.controller_kind(s.id) for s in sc.ships})
    meta.update({k: str(v) for k, v in (extra or {}).items()})
    return meta


def new_run_dir(out: str | Path, name: str, run: str | None = None) -> tuple[str, Path]:
    """A new directory `out`/<run> (absolute) for one run, never one that exists: the given run name
    or <scenario>-<date>-<time>, suffixed -2, -3, ... if taken (created atomically, so two launches at
    once cannot share one). Says so on stdout when the name had to change. ValueError for a name
    that breaks the naming rule, OSError when `out` cannot hold a new directory."""
    if run is not None:
        problem = name_problem(run)
        if problem:
            raise ValueError(f"--run-name {problem}")
    base = run or f"{name}-{time.strftime('%Y%m%d-%H%M%S')}"
    root = Path(out).resolve()
    root.mkdir(parents=True, exist_ok=True)
    for i in range(1, 10_000):
        candidate = base if i == 1 else f"{base}-{i}"
        try:
            (root / candidate).mkdir()
        except FileExistsError:
            continue
        if i > 1 and run is not None:
            print(f"run name {base!r} is taken in {root}: this run is {candidate!r}", flush=True)
        return candidate, root / candidate
    raise OSError(f"no free run name {base}-N in {root}")


def node_counts(run: Path | RunData) -> dict[str, dict]:
    """What each node counted of its own work (published, refused, dropped by link faults), by node,
    as it said on the bus when it left (an event of kind NODE_COUNTS, recorded with the run) and, for
    the recorder, what it wrote into the file's metadata. `run`: the run's data, or its directory,
    logs directory or run.mcap. A node killed with SIGKILL (or ended after the recorder) has none."""
    from logging_tools.mcap_io import RunData, read_run  # noqa: F811 - at run time, not at import
    from logging_tools.report import node_counts_of

    if not isinstance(run, RunData):
        path = Path(run)
        if path.is_dir():
            path = (path.parent if path.name == "logs" else path) / "run.mcap"
        run = read_run(path, quiet=True)
    return node_counts_of(run)
