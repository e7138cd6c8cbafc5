"""The paper's case study (Section 4) end to end, and the other path types."""

import numpy as np
import pytest
from conftest import ROOT

from fleet.metrics import formation_error, leader_track, time_to_slot
from fleet.scenario import load_scenario
from launch.inprocess import run_inprocess


def test_case_study_every_ship_in_its_slot(paper_run):
    sc, res, _, _ = paper_run
    leader = leader_track(sc, len(res.steps))
    for i, sid in enumerate(sc.ship_ids):
        err = formation_error(sc, sid, res.steps, res.eta[:, i], leader)
        ts = time_to_slot(res.t, err)
        assert ts is not None and ts <= 60.0, (sid, ts)  # within 0.1 m for good by t = 60 s
        assert err[-1] < 1e-3, (sid, err[-1])  # within 1 mm at t = 200 s


def test_case_study_estimates_and_synchronization(paper_run, tmp_path):
    sc, res, path, sent = paper_run
    from fleet.messages import decode

    b = sc.b()
    for sid in sc.ship_ids:
        last = decode("guidance", sent[f"fleet/paper-test/ship/{sid}/guidance"][-1])
        assert np.abs(np.array(last.b_hat) - b).max() < 0.01  # |b_hat - b| small at the end
        assert abs(last.omega_tilde) < 1e-3  # synchronized with the leader
        assert abs(last.s_tilde) < 1e-3 and abs(last.e_tilde) < 1e-3


def test_formation_error_independent_of_telemetry(paper_run):
    """The formation error from states + scenario agrees with the vessels' own s~, e~, omega~ at the end."""
    sc, res, _, sent = paper_run
    from fleet.messages import decode

    leader = leader_track(sc, len(res.steps))
    for i, sid in enumerate(sc.ship_ids):
        err = formation_error(sc, sid, res.steps, res.eta[:, i], leader)
        g = decode("guidance", sent[f"fleet/paper-test/ship/{sid}/guidance"][-1])
        assert err[-1] <= abs(g.s_tilde) + abs(g.e_tilde) + 2 * abs(g.omega_tilde) + 1e-6
        # leader track is the vessels' own varpi_1 to the last bit
        assert g.varpi_1 == leader[-1]


@pytest.mark.parametrize("name, duration", [("line", 60.0), ("circle", 80.0), ("waypoints", 60.0)])
def test_other_paths_converge(name, duration):
    sc, _ = load_scenario(ROOT / "scenarios" / f"{name}.toml")
    steps = int(round(duration / sc.timing.dt))
    res = run_inprocess(sc, name, lambda *a: None, steps=steps, progress=False)
    leader = leader_track(sc, steps + 1)
    for i, sid in enumerate(sc.ship_ids):
        err = formation_error(sc, sid, res.steps, res.eta[:, i], leader)
        assert err[0] > 1.0  # it starts out of formation
        assert err[-1] < 0.05 and err[-1] < 0.02 * err[0], (name, sid, err[-1])  # measured <= 0.037 m
        assert time_to_slot(res.t, err) is not None
