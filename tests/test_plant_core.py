"""The plant's numerics without I/O: the fault-step rule, held tau, saturation, plant-side faults."""

import itertools
import math
from fractions import Fraction

import msgspec
import numpy as np
import pytest
from conftest import ROOT

from fleet.faults import CommandDelayFault, CommandLossFault, DisturbanceFault, KillFault, ThrustLimitFault, fault_step
from fleet.messages import SCHEMA_VERSION, Command
from fleet.model import CYBERSHIP_II
from fleet.scenario_toml import load_scenario
from plant.core import PlantCore
from plant.integrator import rk4_step

pytestmark = pytest.mark.timeout(60)  # pure numerics: seconds at most, even under load


def _nearest_step(t: float, dt: float) -> int:
    """The nearest step in exact decimal arithmetic (t and dt as written): floor(t/dt + 1/2)."""
    return math.floor(Fraction(repr(t)) / Fraction(repr(dt)) + Fraction(1, 2))


@pytest.mark.parametrize("dt", [0.01, 0.05, 0.1, 0.03])
def test_fault_step_is_the_nearest_step(dt):
    """A fault due at t lands on the step nearest to t. Exactly half way between two steps the
    answer depends on how t/dt rounds in binary (0.015 s lands on step 2, 0.145 s on step 14), so
    the points checked here keep a millionth of a step away from the half-way points."""
    rng = np.random.default_rng(7)
    ts = [0.0, 3.0, 10.0, 99.99, 30.0]
    ts += [round((k + 0.5 + d) * dt, 12) for k in range(0, 2000, 37) for d in (-1e-6, 1e-6)]
    ts += [round(t, 6) for t in rng.uniform(0, 200, 500).tolist()]
    for t in ts:
        frac = Fraction(repr(t)) / Fraction(repr(dt))
        if abs(frac - math.floor(frac) - Fraction(1, 2)) < Fraction(1, 10**7):
            continue  # a random draw on a half-way point
        assert fault_step(t, dt) == _nearest_step(t, dt), (t, dt)
    for k in range(0, 5000, 101):  # on the grid: that step itself
        assert fault_step(k * dt, dt) == k
        assert fault_step(round(k * dt, 10), dt) == k


@pytest.fixture(scope="module")
def thrust_sc():
    sc, _ = load_scenario(ROOT / "scenarios" / "paper.toml")
    return sc


def test_plant_starts_at_the_scenario_state_and_publishes_it(thrust_sc):
    sc = thrust_sc
    core = PlantCore(sc)
    assert core.step == 0 and core.t == 0.0 and core.model is CYBERSHIP_II
    assert np.array_equal(core.b, sc.b())
    assert not core.limited and np.all(np.isinf(core.limit))
    for st, ship in zip(core.states(), sc.ships, strict=True):
        assert st.version == SCHEMA_VERSION and st.ship == ship.id and st.step == 0 and st.t == 0.0
        assert st.eta == tuple(ship.eta0) and st.nu == tuple(ship.nu0)


def test_advance_integrates_each_ship_with_its_own_held_tau(thrust_sc):
    sc = thrust_sc
    core = PlantCore(sc)
    x0 = core.x.copy()
    core.apply(Command(SCHEMA_VERSION, sc.ship_ids[1], 0, 0.0, (3.0, -1.0, 0.2)))
    tau = np.zeros((3, 3))
    tau[1] = (3.0, -1.0, 0.2)
    core.advance()
    assert core.step == 1 and core.t == pytest.approx(sc.timing.dt, abs=0)
    assert np.array_equal(core.x, rk4_step(CYBERSHIP_II, x0, tau, sc.b(), sc.timing.dt))
    # tau is held: the next step integrates with the same command
    x1 = core.x.copy()
    core.advance()
    assert np.array_equal(core.x, rk4_step(CYBERSHIP_II, x1, tau, sc.b(), sc.timing.dt))
    assert [s.step for s in core.states()] == [2, 2, 2]
    assert core.states()[1].t == 2 * sc.timing.dt


def test_plant_side_faults_land_on_their_step_and_act(thrust_sc):
    dt = thrust_sc.timing.dt
    faults = [ThrustLimitFault(ship=3, t=0.025, limit=(0.5, 100.0, 100.0)),  # half-step: lands on step 3
              DisturbanceFault(t=0.04, magnitude=2.0, from_deg=90.0),
              CommandLossFault(ship=2, t=0.04, duration=1.0, probability=0.5),
              CommandDelayFault(ship=1, t=0.05, duration=1.0, delay_ms=20.0),
              KillFault(ship=1, t=0.02)]  # a process fault: not the plant's
    sc = msgspec.structs.replace(thrust_sc, faults=faults)
    core = PlantCore(sc)
    assert len(core.plant_faults) == 4
    core.tau[:] = 5.0
    seen = {}
    for _ in range(6):
        seen[core.step] = core.apply_due_faults()
        x = core.x.copy()
        lim = core.limit.copy()
        core.advance()
        assert np.array_equal(core.x, rk4_step(CYBERSHIP_II, x, np.clip(core.tau, -lim, lim), core.b, dt))
    assert fault_step(0.025, dt) == 3
    assert seen[0] == seen[1] == seen[2] == []
    assert seen[3] == [("fault", 3, {"kind": "thrust_limit", "limit": [0.5, 100.0, 100.0]})]
    assert [d["kind"] for _, _, d in seen[4]] == ["disturbance", "command_loss"]
    assert seen[5] == [("fault", 1, {"kind": "command_delay", "ship": 1, "t": 0.05, "duration": 1.0,
                                     "delay_ms": 20.0})]  # announced only: the plant node delays
    assert np.array_equal(core.b, [0.0, -2.0, 0.0])  # 2 N from the east pushes west
    assert seen[4][0] == ("fault", None, {"kind": "disturbance", "magnitude": 2.0, "from_deg": 90.0,
                                          "b": [0.0, -2.0, 0.0]})
    assert core.limited and np.array_equal(core.limit[2], [0.5, 100.0, 100.0])
    assert np.all(np.isinf(core.limit[:2]))
    # saturated: ship 3's surge thrust of 5 N was clipped to 0.5 N from step 3 on
    assert math.isclose(np.clip(core.tau, -core.limit, core.limit)[2, 0], 0.5)


def test_fault_step_at_half_way_points_is_pinned():
    """Regression pins of the rule at exact half-way points, where binary rounding decides (the
    docstring's window k dt - dt/2 <= t < k dt + dt/2, evaluated in floats)."""
    assert fault_step(0.015, 0.01) == 2
    assert fault_step(0.145, 0.01) == 14
    assert fault_step(0.005, 0.01) == 1 and fault_step(0.025, 0.01) == 3


def _windows_holding(t: float, dt: float) -> list[int]:
    """Every step c whose window c dt - dt/2 <= t < c dt + dt/2, evaluated in floats, holds t,
    found by trying all steps near t/dt."""
    f = math.floor(t / dt)
    return [c for c in range(f - 3, f + 4) if c * dt - 0.5 * dt <= t < c * dt + 0.5 * dt]


def test_fault_step_at_window_edges_follows_the_float_windows():
    """At the edges of the step windows (each edge itself, one ulp either side, the half-way point
    computed two ways) the windows of neighbouring steps, evaluated in floats, may leave a gap or
    overlap by an ulp. The rule: the step of the window holding t; where none holds it, or two do
    and one is the rounded nearest floor(t/dt + 1/2), that nearest one."""
    used = set()
    for dt, k in itertools.product((0.01, 0.05, 0.1, 0.03), range(3000)):
        lo, hi = k * dt - 0.5 * dt, k * dt + 0.5 * dt
        for t in (lo, hi, math.nextafter(lo, -1.0), math.nextafter(lo, math.inf), math.nextafter(hi, -1.0),
                  math.nextafter(hi, math.inf), (k + 0.5) * dt, round((k + 0.5) * dt, 12)):
            if t < 0.0:
                continue
            held, nearest = _windows_holding(t, dt), math.floor(t / dt + 0.5)
            if not held or nearest in held:
                want = nearest
            else:
                assert len(held) == 1, (t, dt, held)
                want = held[0]
            assert fault_step(t, dt) == want, (t, dt, held, nearest)
            used.add(want - nearest)
    assert used == {-1, 0, 1}  # the windows do disagree with the rounding, both ways, at these steps


def test_a_thrust_limit_in_the_scenario_saturates_from_the_start(thrust_sc):
    sc = thrust_sc
    ships = [msgspec.structs.replace(s, thrust_limit=(0.5, 0.2, 0.1)) if s.id == 2 else s for s in sc.ships]
    sc = msgspec.structs.replace(sc, ships=ships)
    core = PlantCore(sc)
    assert core.limited and np.array_equal(core.limit[1], [0.5, 0.2, 0.1]) and np.all(np.isinf(core.limit[[0, 2]]))
    core.tau[:] = (3.0, -3.0, 1.0)
    x0 = core.x.copy()
    core.advance()
    want_tau = np.array([[3.0, -3.0, 1.0], [0.5, -0.2, 0.1], [3.0, -3.0, 1.0]])
    assert np.array_equal(core.x, rk4_step(CYBERSHIP_II, x0, want_tau, sc.b(), sc.timing.dt))


def test_states_report_the_tau_held_and_the_axes_clipped(thrust_sc):
    """Each state carries the tau the plant held over the step that led to it, after saturation,
    and which axes were clipped: |tau_i| > limit_i, written out here per axis."""
    sc = thrust_sc
    ships = [msgspec.structs.replace(s, thrust_limit=(0.5, 0.2, 0.1)) if s.id == 2 else s for s in sc.ships]
    core = PlantCore(msgspec.structs.replace(sc, ships=ships))
    assert all(st.tau_applied == (0.0, 0.0, 0.0) and st.saturated == (False, False, False) for st in core.states())
    asked = [(3.0, -3.0, 0.05), (0.4, -0.1, -0.3), (-0.2, 0.15, 0.02)]  # ships 1, 2, 3
    assert list(sc.ship_ids) == [1, 2, 3]
    for sid, tau in zip(sc.ship_ids, asked, strict=True):
        core.apply(Command(SCHEMA_VERSION, sid, 0, 0.0, tau))
    core.advance()
    st = {s.ship: s for s in core.states()}
    limited = 2  # the ship given a thrust limit above
    lim = (0.5, 0.2, 0.1)
    for sid, tau in zip(sc.ship_ids, asked, strict=True):
        if sid == limited:
            want = tuple(max(-b, min(b, x)) for x, b in zip(tau, lim, strict=True))
            clipped = tuple(abs(x) > b for x, b in zip(tau, lim, strict=True))
        else:
            want, clipped = tau, (False, False, False)
        assert st[sid].tau_applied == want and st[sid].saturated == clipped, sid
    assert st[limited].saturated == (False, False, True)  # -0.1 and 0.4 are inside; 0.3 > 0.1 is not
    # no limit anywhere: nothing clipped, the command held as it came
    free = PlantCore(sc)
    free.apply(Command(SCHEMA_VERSION, sc.ship_ids[0], 0, 0.0, (50.0, -50.0, 9.0)))
    free.advance()
    assert free.states()[0].tau_applied == (50.0, -50.0, 9.0) and free.states()[0].saturated == (False,) * 3


def test_plausible_is_within_the_hulls_bound_on_every_axis(thrust_sc):
    """A thrust is applied only within 100 g of the hull on each axis (the bound written out from
    the published coefficients), the bound itself included, either sign."""
    core = PlantCore(thrust_sc)
    g100 = 100 * 9.81
    bound = (g100 * (23.8 + 2.0), g100 * (23.8 + 10.0), g100 * (1.76 + 1.0) / (1.255 / 2))
    assert core.plausible(bound) and core.plausible(tuple(-b for b in bound)) and core.plausible((0.0, 0.0, 0.0))
    for axis in range(3):
        for sign in (1.0, -1.0):
            over = [0.0, 0.0, 0.0]
            over[axis] = sign * bound[axis] * (1 + 1e-9)
            assert not core.plausible(tuple(over)), (axis, sign)
            over[axis] = sign * bound[axis] * (1 - 1e-9)
            assert core.plausible(tuple(over)), (axis, sign)


def test_states_cross_the_wire_unchanged_from_the_first_step(thrust_sc):
    """What the plant publishes decodes back, by the message schema, to what it built: three
    components of tau, three bools, at step 0 (nothing held yet) and after a step."""
    from fleet.messages import decode, encode

    core = PlantCore(thrust_sc)
    for _ in range(2):
        for st in core.states():
            back = decode("state", encode(st))
            assert back == st and len(back.tau_applied) == 3 and len(back.saturated) == 3
            assert all(type(x) is bool for x in st.saturated) and all(type(x) is float for x in st.tau_applied)
        core.advance()
