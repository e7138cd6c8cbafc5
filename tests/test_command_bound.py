"""The one rule for a command against the hull's physical bound (`fleet.model.within_command_bound`),
and the three places that apply it (the vessel before sending, the plant's gate before applying, the
report when it rebuilds what the plant could have applied) agreeing with it command by command."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fleet.law import ControllerState
from fleet.messages import ImplausibleThrust
from fleet.model import CYBERSHIP_II, command_bound, within_command_bound
from fleet.vessel import answer_messages
from logging_tools.report import applicable_commands
from plant.core import PlantCore

pytestmark = pytest.mark.timeout(60)  # pure numerics, no process: seconds at most, even under load

BOUND = (1000.0, 2000.0, 300.0)


def _by_hand(tau, bound) -> bool:
    """The rule written out on its own: every axis |tau_i| <= bound_i, NaN never within."""
    for x, b in zip(tau, bound, strict=True):
        if math.isnan(x) or not abs(x) <= b:
            return False
    return True


def test_on_the_bound_is_within_and_one_ulp_past_it_is_not_on_each_axis_and_sign():
    assert within_command_bound((0.0, 0.0, 0.0), BOUND) is True
    assert within_command_bound(BOUND, BOUND) is True
    for axis in range(3):
        for sign in (1.0, -1.0):
            at = [0.0, 0.0, 0.0]
            at[axis] = sign * BOUND[axis]
            past = list(at)
            past[axis] = sign * math.nextafter(BOUND[axis], math.inf)
            assert within_command_bound(tuple(at), BOUND) is True, (axis, sign)
            assert within_command_bound(tuple(past), BOUND) is False, (axis, sign)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_non_finite_component_on_any_axis_is_never_within(bad):
    for axis in range(3):
        tau = [1.0, 1.0, 1.0]
        tau[axis] = bad
        assert within_command_bound(tuple(tau), BOUND) is False, axis


def test_many_commands_at_once_agree_row_by_row_with_the_rule_written_out():
    """(n, 3) commands given as columns: the answer of each row is the one-command answer and the
    hand-written one, for random commands around the bound, exact bounds and non-finite entries."""
    rng = np.random.default_rng(3)
    tau = rng.uniform(-1.5, 1.5, size=(400, 3)) * np.array(BOUND)
    tau[:6] = [BOUND, [-b for b in BOUND], [BOUND[0], 0.0, np.nan], [0.0, np.inf, 0.0],
               [np.nextafter(BOUND[0], np.inf), 0.0, 0.0], [0.0, 0.0, -np.nextafter(BOUND[2], np.inf)]]
    got = within_command_bound(tau.T, BOUND)
    assert got.shape == (400,) and got.dtype == bool
    want = [_by_hand(row, BOUND) for row in tau.tolist()]
    assert got.tolist() == want
    assert got.tolist() == [bool(within_command_bound(tuple(row), BOUND)) for row in tau.tolist()]
    assert want[:6] == [True, True, False, False, False, False] and 0 < sum(want) < 400


def test_the_vessel_the_plant_and_the_report_apply_the_same_bound(paper):
    """A command on the hull's bound passes all three; one ulp past it on any axis is refused by the
    vessel (ImplausibleThrust), the plant's gate (not plausible) and the report (not applicable)."""
    sc, _ = paper
    bound = command_bound(CYBERSHIP_II)
    core = PlantCore(sc)
    now = ControllerState((0.0, 0.0, 0.0), 0.0, 0.0)

    def vessel_sends(tau) -> bool:
        try:
            answer_messages(1, 0, 0.0, tau, now, 0.0, 0.0, 0.0, 0.0, (0.0, 0.0, 0.0), 0.0, 0.0, 0.0, 0.0, bound)
        except ImplausibleThrust:
            return False
        return True

    cases = [bound, tuple(-b for b in bound)]
    for axis in range(3):
        past = [0.0, 0.0, 0.0]
        past[axis] = -math.nextafter(bound[axis], math.inf)
        cases.append(tuple(past))
    expected = [True, True, False, False, False]
    assert [vessel_sends(c) for c in cases] == expected
    assert [core.plausible(c) for c in cases] == expected
    tau = np.array(cases)
    steps = np.arange(len(cases))
    t_ok, tau_ok = applicable_commands(sc, steps, steps * sc.timing.dt, tau)
    assert tau_ok.tolist() == [list(c) for c, e in zip(cases, expected, strict=True) if e]
