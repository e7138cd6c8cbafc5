"""The plant's propeller allocation (`fleet.model.allocate`) against its theory: two fixed stern
propellers at +-arm make tau = B T with B = [[1, 1], [0, 0], [arm, -arm]], T = (T_p, T_s); a
command's thrusts are B's left inverse on (X, N), each clipped to [thrust_min, thrust_max]
on its own. Checked against that map written out here, on random commands and on the bounds."""

from __future__ import annotations

import numpy as np
import pytest

from fleet.model import CYBERSHIP_II, OTTER, allocate, propeller_thrusts

PR = OTTER.propellers
B = np.array([[1.0, 1.0], [0.0, 0.0], [PR.arm, -PR.arm]])  # T -> tau


def made_by(tp: float, ts: float) -> np.ndarray:
    return B @ np.array([tp, ts])


def test_the_thrusts_asked_are_the_left_inverse_of_the_propeller_map():
    rng = np.random.default_rng(20)
    for _ in range(200):
        tp, ts = rng.uniform(-300.0, 300.0, size=2)
        X, _, N = made_by(tp, ts)
        got = propeller_thrusts(PR, X, N)
        assert got == pytest.approx((tp, ts), rel=1e-12, abs=1e-9)


def test_within_the_bounds_the_hull_makes_the_command_and_flags_nothing():
    rng = np.random.default_rng(21)
    for _ in range(200):
        tp, ts = rng.uniform(PR.thrust_min, PR.thrust_max, size=2)
        X, _, N = made_by(tp, ts)
        made, flags = allocate(OTTER, (X, 0.0, N))
        assert made == pytest.approx((X, 0.0, N), rel=1e-12, abs=1e-9)
        assert flags == (False, False, False)


def test_beyond_the_bounds_each_propeller_is_clipped_on_its_own_and_x_and_n_are_flagged():
    rng = np.random.default_rng(22)
    for _ in range(300):
        tp, ts = rng.uniform(-400.0, 400.0, size=2)
        X, _, N = made_by(tp, ts)
        made, flags = allocate(OTTER, (X, 0.0, N))
        want = made_by(np.clip(tp, PR.thrust_min, PR.thrust_max), np.clip(ts, PR.thrust_min, PR.thrust_max))
        assert made == pytest.approx(tuple(want), rel=1e-12, abs=1e-9)
        outside = not (PR.thrust_min <= tp <= PR.thrust_max and PR.thrust_min <= ts <= PR.thrust_max)
        # (a request a rounding away from a bound may land on either side: skip those few)
        near = min(abs(v - b) for v in (tp, ts) for b in (PR.thrust_min, PR.thrust_max)) < 1e-9
        if not near:
            assert flags == (outside, False, outside), (tp, ts)


@pytest.mark.parametrize(("tp", "ts"), [
    (150.0, 0.0),  # port above its top, starboard within: port alone clipped
    (0.0, 150.0),
    (-100.0, 10.0),  # port below its bottom
    (10.0, -100.0),
    (-100.0, -100.0),  # both below: the most astern thrust
    (150.0, -100.0),  # one above, one below: the hardest turn
])
def test_one_propeller_clipped_leaves_the_other_as_asked(tp, ts):
    X, _, N = made_by(tp, ts)
    made, flags = allocate(OTTER, (X, 0.0, N))
    cp, cs = min(max(tp, PR.thrust_min), PR.thrust_max), min(max(ts, PR.thrust_min), PR.thrust_max)
    assert made == pytest.approx((cp + cs, 0.0, PR.arm * (cp - cs)), rel=1e-12, abs=1e-9)
    assert flags == (True, False, True)


def test_a_thrust_exactly_at_a_bound_is_made_and_not_flagged():
    for tp, ts in ((PR.thrust_max, PR.thrust_max), (PR.thrust_min, PR.thrust_min)):
        X = tp + ts  # N = 0: both propellers asked exactly the bound
        made, flags = allocate(OTTER, (X, 0.0, 0.0))
        assert made == (X, 0.0, 0.0) and flags == (False, False, False)


@pytest.mark.parametrize("Y", [5.0, -5.0, 1e-12])
def test_a_sway_force_is_never_made_and_always_flagged_alone(Y):
    made, flags = allocate(OTTER, (10.0, Y, 2.0))
    assert made[1] == 0.0
    assert made == pytest.approx((10.0, 0.0, 2.0), rel=1e-12)
    assert flags == (False, True, False)


def test_no_sway_asked_is_no_sway_flagged_and_the_made_command_is_three_floats():
    made, flags = allocate(OTTER, (10.0, 0.0, 2.0))
    assert flags == (False, False, False) and len(made) == 3 and made[1] == 0.0


def test_a_fully_actuated_hull_makes_every_command_as_asked():
    rng = np.random.default_rng(23)
    for _ in range(50):
        tau = rng.uniform(-1e4, 1e4, size=3).tolist()
        made, flags = allocate(CYBERSHIP_II, tau)  # (a list in: the command a tuple out, as the plant stores it)
        assert made == tuple(tau) and isinstance(made, tuple) and flags == (False, False, False)
