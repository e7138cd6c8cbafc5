"""The sea in the plant (docs/sea.md), through the one plant machine both engines drive: a ship with no
thrust drifts with the water; the wind at a known angle pushes as the coefficient table says by
hand; an empty sea is the still-water plant to the bit; every process replays from its seed and
draws from its own stream."""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest
from conftest import ROOT

from fleet.messages import ShipState, encode
from fleet.model import CYBERSHIP_II
from fleet.scenario_toml import parse_scenario
from plant.integrator import rk4_step
from plant.machine import PlantMachine

pytestmark = pytest.mark.timeout(120)

PAPER = (ROOT / "scenarios" / "paper.toml").read_text()
SEA = (ROOT / "scenarios" / "sea" / "paper_sea.toml").read_text()

# Cybership II's surge damping (Skjetne, Smogeli & Fossen 2004), typed from the paper, not the code
X_U, X_UU, X_UUU = -0.72253, -1.32742, -5.86643


def scenario(sea: str, heading: float = 0.0, magnitude: float = 0.0, dt: float | None = None):
    """The paper's three ships at rest, all heading `heading` (rad), b of this magnitude from the north,
    in this sea."""
    text = PAPER.replace("magnitude = 1.0", f"magnitude = {magnitude}")
    for psi in ("0.3", "0.7853981633974483", "1.3"):
        text = text.replace(f", {psi}]", f", {heading!r}]")
    if dt is not None:  # the gains' sampled updates need gamma dt <= 1
        text = text.replace("dt = 0.01", f"dt = {dt}").replace("gamma = 100.0", f"gamma = {1.0 / dt}")
    return parse_scenario(text + "\n" + sea)


def drive(sc, steps: int) -> list[list]:
    """The plant machine, no vessel answering (no thrust): each step's states, steps 0..`steps`."""
    pm = PlantMachine(sc)
    out = []
    for k in range(steps + 1):
        pm.publish()
        out.append([o.msg for o in pm.take() if o.topic == "state"])
        if k < steps:
            pm.advance()
    return out


def test_a_ship_with_no_thrust_drifts_until_it_moves_with_the_water():
    """0.1 m/s flowing east, the ships heading east, no b: each ends moving east at the water's speed,
    over the last 100 s 10 m east, and the force its still-water model sees is the surge drag at
    0.1 m/s along the flow, d11(0.1) 0.1 = 0.0914 N by hand from the published coefficients."""
    sc = scenario("[sea.current]\nspeed = 0.1\ndirection_deg = 90.0\n", heading=math.pi / 2, dt=0.1)
    steps = round(500.0 / sc.timing.dt)  # 14 of the hull's slowest time constants (about 38 s)
    states = drive(sc, steps)
    drag = -(X_U + X_UU * 0.1 + X_UUU * 0.01) * -0.1  # D(nu) nu, u = 0.1: the force the water does not give
    for before, after in zip(states[-1 - round(100.0 / sc.timing.dt)], states[-1], strict=True):
        assert after.nu[0] == pytest.approx(0.1, abs=1e-6) and abs(after.nu[1]) < 1e-6 and abs(after.nu[2]) < 1e-9
        assert after.eta[1] - before.eta[1] == pytest.approx(10.0, abs=1e-3)
        assert abs(after.eta[0] - before.eta[0]) < 1e-4
        assert after.current == pytest.approx((0.0, 0.1), abs=1e-15)
        assert after.b_env[0] == pytest.approx(0.0, abs=1e-6)
        assert after.b_env[1] == pytest.approx(-drag, rel=1e-4) and -drag == pytest.approx(0.09139, rel=1e-4)
    assert states[0][0].nu == (0.0, 0.0, 0.0)  # it starts at rest over the ground: the water moves past it


def _by_hand(wind_speed: float, relative_from_bow_deg: float, u: float = 0.0, v: float = 0.0) -> tuple:
    """Fossen's simple wind model on Cybership II's windage, evaluated by hand for a ship moving at
    (u, v): q = rho_a V_rw^2 / 2, gamma_rw = -atan2(v_rw, u_rw) of the air relative to the ship,
    X = -0.5 q cos(g) A_F, Y = 0.7 q sin(g) A_L, N = 0.08 q sin(2g) A_L L_oa, with A_F = 0.29 * 0.1,
    A_L = 1.255 * 0.1, L_oa = 1.255."""
    air_to = math.radians(relative_from_bow_deg + 180.0)  # where the air goes, from the bow
    u_rw, v_rw = u - wind_speed * math.cos(air_to), v - wind_speed * math.sin(air_to)
    q = 0.5 * 1.225 * (u_rw**2 + v_rw**2)
    g = -math.atan2(v_rw, u_rw)
    return (-0.5 * math.cos(g) * q * 0.029, 0.7 * math.sin(g) * q * 0.1255, 0.08 * math.sin(2 * g) * q * 0.1255 * 1.255)


@pytest.mark.parametrize(("from_deg", "heading_deg"), [(90.0, 0.0), (45.0, 0.0), (200.0, 110.0)])
def test_the_wind_at_a_known_angle_pushes_as_the_table_says_by_hand(from_deg, heading_deg):
    """A ship at rest in a steady wind: its state's b_env is R(psi) of the table's force, and its first
    step is the still-water step with that force as its thrust (the wind held over the step)."""
    sc = scenario(f"[sea.wind]\nspeed = 2.0\nfrom_deg = {from_deg}\n", heading=math.radians(heading_deg))
    X, Y, N = _by_hand(2.0, from_deg - heading_deg)
    if (from_deg, heading_deg) == (90.0, 0.0):  # a beam wind from starboard: 0.215 N to port
        assert (X, Y, N) == pytest.approx((0.0, -0.21523, 0.0), abs=1e-5)
    s0, s1 = drive(sc, 1)
    psi = math.radians(heading_deg)
    c, s = math.cos(psi), math.sin(psi)
    for st in s0:
        assert st.b_env == pytest.approx((c * X - s * Y, s * X + c * Y, N), abs=1e-12)
    x0 = np.array([list(st.eta) + list(st.nu) for st in s0])
    want = rk4_step(CYBERSHIP_II, x0, np.array([[X, Y, N]] * 3), np.zeros(3), sc.timing.dt)
    got = np.array([list(st.eta) + list(st.nu) for st in s1])
    assert np.allclose(got, want, rtol=0, atol=1e-15)
    assert np.abs(got[:, 3:] - x0[:, 3:]).max() > 1e-5  # it did move
    for st in s1:  # moving and turning, it meets the air at another angle and speed
        X, Y, N = _by_hand(2.0, from_deg - math.degrees(st.eta[2]), st.nu[0], st.nu[1])
        c, s = math.cos(st.eta[2]), math.sin(st.eta[2])
        assert st.b_env == pytest.approx((c * X - s * Y, s * X + c * Y, N), abs=1e-12)


def test_an_empty_sea_is_the_still_water_plant_to_the_bit():
    """The relative-velocity equations with no current are the still-water equations: a [sea] with no
    process gives every state's eta and nu of the run without one, to the bit, only with b_env = b
    and a zero current added. (Without a [sea] table the bytes are the reference recordings'.)"""
    text = PAPER.replace("duration = 200.0", "duration = 2.0")
    still, empty = parse_scenario(text), parse_scenario(text + "\n[sea]\nseed = 3\n")
    from launch.inprocess import run_inprocess

    sent: dict[str, list[bytes]] = {}
    a = run_inprocess(still, "r", lambda *_: None, progress=False)
    b = run_inprocess(empty, "r", lambda k, p, ns: sent.setdefault(k, []).append(p), progress=False)
    assert np.array_equal(a.eta, b.eta) and np.array_equal(a.nu, b.nu) and np.array_equal(a.tau, b.tau)
    first = msgspec.json.decode(sent["fleet/r/ship/1/state"][0])
    assert first["b_env"] == [-1.0, 0.0, 0.0] and first["current"] == [0.0, 0.0]
    plain = ShipState(1, 1, 0, 0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    assert b"b_env" not in encode(plain) and b"current" not in encode(plain)


def _states(text: str, steps: int) -> list[bytes]:
    from launch.inprocess import run_inprocess

    sent: dict[str, list[bytes]] = {}
    run_inprocess(parse_scenario(text), "r", lambda k, p, ns: sent.setdefault(k, []).append(p), steps=steps,
                  progress=False)
    return sent["fleet/r/ship/2/state"]


def test_the_sea_replays_from_its_seed_and_each_process_keeps_its_own_stream():
    """The same seed: the same bytes. Another seed: another sea. Waves switched off: the current's draws
    (no shear: the same at every ship) stay what they were."""
    sea = SEA.replace("shear = 0.001", "shear = 0.0")
    one, again = _states(sea, 150), _states(sea, 150)
    assert one == again
    other = _states(sea.replace("seed = 1", "seed = 2"), 150)
    assert other[0] != one[0] and other[-1] != one[-1]
    calm = sea[:sea.index("[sea.waves]")]
    no_waves = _states(calm, 150)
    assert no_waves[-1] != one[-1]
    cur = [msgspec.json.decode(p)["current"] for p in one]
    assert [msgspec.json.decode(p)["current"] for p in no_waves] == cur
    assert len({tuple(c) for c in cur}) > 100  # it does vary, step by step


def test_a_ship_moves_and_feels_the_same_sea_to_the_bit_in_a_small_fleet_and_a_large_one():
    """The paper's three ships alone (stepped on floats) and among 13 (on arrays), no thrust, every
    sea model on: the same states and the same b_env and current, to the last bit."""
    table = SEA[SEA.index("\n[sea]\n"):]
    more = "".join(f"\n[[ships]]\nid = {i}\nslot = [{-2.0 * i}, 0.0]\neta0 = [{i}.0, {-i}.0, {0.1 * i}]\n"
                   for i in range(4, 14))
    small, large = parse_scenario(PAPER + table), parse_scenario(PAPER + more + table)
    assert len(large.ships) == 13
    for a, b in zip(drive(small, 120), drive(large, 120), strict=True):
        assert [encode(s) for s in a] == [encode(s) for s in b[:3]]


def test_the_laws_estimate_finds_the_sea_force_b_env_not_the_scenarios_b():
    """b_env is what b_hat estimates: on a straight line in a steady current and wind (no gusts, no
    waves), the adaptive law, which knows nothing of either, settles on each ship's b_env. After
    120 s each b_hat is within a tenth of the sea's own share (b_env - b) of b_env (0.009 N of about
    0.24 N measured), on every axis."""
    from launch.inprocess import run_inprocess

    text = (ROOT / "scenarios" / "line.toml").read_text().replace("duration = 100.0", "duration = 120.0")
    text = text.replace("dt = 0.01", "dt = 0.05").replace("gamma = 100.0", "gamma = 20.0")  # gamma dt <= 1
    sc = parse_scenario(text + "\n[sea]\nseed = 3\n\n[sea.current]\nspeed = 0.08\ndirection_deg = 100.0\n"
                        "\n[sea.wind]\nspeed = 2.0\nfrom_deg = 200.0\n")
    sent: dict[str, list[bytes]] = {}
    run_inprocess(sc, "r", lambda k, p, ns: sent.setdefault(k, []).append(p), progress=False)
    b = sc.b()
    for sid in sc.ship_ids:
        b_env = np.array(msgspec.json.decode(sent[f"fleet/r/ship/{sid}/state"][-1])["b_env"])
        b_hat = np.array(msgspec.json.decode(sent[f"fleet/r/ship/{sid}/guidance"][-1])["b_hat"])
        share = np.linalg.norm(b_env - b)
        assert share > 0.2  # the sea adds a fifth of a newton to the scenario's 0.5 N
        assert np.abs(b_hat - b_env).max() < 0.1 * share, (b_hat, b_env)
