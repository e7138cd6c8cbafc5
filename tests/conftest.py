from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))

from fleet.scenario_toml import load_scenario  # noqa: E402


@pytest.fixture(scope="session")
def paper():
    sc, text = load_scenario(ROOT / "scenarios" / "paper.toml")
    return sc, text


@pytest.fixture(scope="session")
def paper_run(paper, tmp_path_factory):
    """The full 200 s case study, in-process, recorded to MCAP once for the session."""
    from launch.inprocess import run_inprocess
    from launch.runinfo import run_metadata
    from logging_tools.mcap_io import RunWriter, StepSink

    sc, text = paper
    d = tmp_path_factory.mktemp("paper")
    sent: dict[str, list[bytes]] = {}

    w = RunWriter.for_scenario(d / "run.mcap", sc, text, run_metadata(sc, "paper-test", "inprocess", "lockstep"))
    batched = StepSink(w, sc.timing.dt)  # as `fleet run` records

    def sink(key: str, data: bytes, ns: int) -> None:
        sent.setdefault(key, []).append(data)
        batched(key, data, ns)

    res = run_inprocess(sc, "paper-test", sink, progress=False)
    batched.flush()
    w.close()
    return sc, res, d / "run.mcap", sent


def random_states(rng: np.random.Generator, n: int):
    eta = np.column_stack([rng.uniform(-10, 10, n), rng.uniform(-10, 10, n), rng.uniform(-3, 3, n)])
    nu = np.column_stack([rng.uniform(-1, 1, n), rng.uniform(-0.5, 0.5, n), rng.uniform(-0.5, 0.5, n)])
    return eta, nu
