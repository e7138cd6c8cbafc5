"""The paper's case study (Section 4) end to end, and the other path types."""

import numpy as np
import pytest
from conftest import ROOT

from fleet.metrics import formation_error, leader_track, time_to_slot
from fleet.scenario_toml import load_scenario
from launch.inprocess import run_inprocess


def test_case_study_every_ship_in_its_slot(paper_run):
    from fleet.messages import decode

    sc, res, _, sent = paper_run
    guid = {sid: [decode("guidance", d) for d in sent[f"fleet/paper-test/ship/{sid}/guidance"]]
            for sid in sc.ship_ids}
    leader = leader_track(sc, len(res.steps))
    for i, sid in enumerate(sc.ship_ids):
        err = formation_error(sc, sid, res.steps, res.eta[:, i], leader)
        ts = time_to_slot(res.t, err)
        # Regression pins of the measured run (every ship settles within 0.1 m by about 44 s, and
        # ends far below 1 mm): a slower or looser law fails here.
        assert ts is not None and ts <= 60.0, (sid, ts)
        assert err[-1] < 1e-3, (sid, err[-1])
        # Physics beside them: the vessels' V_g = (z_psi^2 + z_nu^T M z_nu)/2 has fallen by orders of
        # magnitude (the CLF (7) decreases by (15); once the transient is over b_hat converges
        # and V_g with it), and the errors of (17) and (48) that the convergence proof drives to
        # zero are small at the end.
        V = np.array([g.V_g for g in guid[sid]])
        assert V[-1] < 1e-6 * V.max(), (sid, V[-1], V.max())
        last = guid[sid][-1]
        assert abs(last.s_tilde) < 1e-3 and abs(last.e_tilde) < 1e-3 and abs(last.omega_tilde) < 1e-3


def test_case_study_estimates_and_synchronization(paper_run, tmp_path):
    sc, res, path, sent = paper_run
    from fleet.messages import decode

    b = sc.b()
    for sid in sc.ship_ids:
        last = decode("guidance", sent[f"fleet/paper-test/ship/{sid}/guidance"][-1])
        assert np.abs(np.array(last.b_hat) - b).max() < 0.01  # |b_hat - b| small at the end
        assert abs(last.omega_tilde) < 1e-3  # synchronized with the leader
        assert abs(last.s_tilde) < 1e-3 and abs(last.e_tilde) < 1e-3


def _slot_distance(sc, sid, varpi_1, eta):
    """|p - (p_1 + R(chi_1) eps_f)| written out here, with chi_1 from the path's tangent."""
    j = sc.build_path().jet(varpi_1)
    chi = np.arctan2(j.y1, j.x1)
    s_f, e_f = sc.ship(sid).slot
    nx = j.x + np.cos(chi) * s_f - np.sin(chi) * e_f
    ny = j.y + np.sin(chi) * s_f + np.cos(chi) * e_f
    return np.hypot(eta[:, 0] - nx, eta[:, 1] - ny)


def test_formation_error_independent_of_telemetry(paper_run):
    """The formation error from states + scenario, with the leader solved independently of the law
    (arc length U_1 t along the path), agrees with the vessels' own s~, e~, omega~ at the end."""
    sc, res, _, sent = paper_run
    from oracle import leader_by_arc_length

    from fleet.messages import decode

    leader = leader_by_arc_length(sc.build_path(), sc.leader.speed, sc.leader.varpi0, res.t)
    # the vessels' leader (RK4 of (5) at dt) is the exact leader to RK4's accuracy
    assert np.abs(leader_track(sc, len(res.steps))[res.steps] - leader).max() < 1e-8
    for i, sid in enumerate(sc.ship_ids):
        err = _slot_distance(sc, sid, leader, res.eta[:, i])
        assert np.allclose(err, formation_error(sc, sid, res.steps, res.eta[:, i]), rtol=0, atol=1e-7)
        g = decode("guidance", sent[f"fleet/paper-test/ship/{sid}/guidance"][-1])
        assert err[-1] <= abs(g.s_tilde) + abs(g.e_tilde) + 2 * abs(g.omega_tilde) + 1e-6
        assert g.varpi_1 == pytest.approx(leader[-1], abs=1e-8)


@pytest.mark.parametrize("name, duration", [("line", 60.0), ("circle", 80.0), ("waypoints", 60.0)])
def test_other_paths_converge(name, duration):
    sc, _ = load_scenario(ROOT / "scenarios" / f"{name}.toml")
    steps = int(round(duration / sc.timing.dt))
    res = run_inprocess(sc, name, lambda *a: None, steps=steps, progress=False)
    leader = leader_track(sc, steps + 1)
    for i, sid in enumerate(sc.ship_ids):
        err = formation_error(sc, sid, res.steps, res.eta[:, i], leader)
        assert err[0] > 1.0  # it starts out of formation
        # Regression pin of measured runs (the worst ship ends a little under 0.04 m from its slot).
        assert err[-1] < 0.05 and err[-1] < 0.02 * err[0], (name, sid, err[-1])
        assert time_to_slot(res.t, err) is not None
