"""What a run did, computed from ship states and the scenario alone (not from vessel telemetry)."""

from __future__ import annotations

import math

import numpy as np

from fleet.law import leader_step
from fleet.paths import path_angle
from fleet.scenario import Scenario

SLOT_TOLERANCE = 0.1  # m: "in its slot"


def leader_track(sc: Scenario, steps: int) -> np.ndarray:
    """varpi_1 at steps 0..steps-1, by the same RK4 the vessels run (5)."""
    ctl = sc.controller_of(sc.ship_ids[0])
    out = np.empty(steps)
    w = float(sc.leader.varpi0)
    for k in range(steps):
        out[k] = w
        w = leader_step(ctl, w)
    return out


def formation_error(sc: Scenario, ship: int, step: np.ndarray, eta: np.ndarray,
                    leader: np.ndarray | None = None) -> np.ndarray:
    """|R(chi_1)^T (p - p_1) - eps_f| at each recorded step: the ship's distance from its slot."""
    if len(step) == 0:
        return np.zeros(0)
    if leader is None or len(leader) <= int(step.max()):
        leader = leader_track(sc, int(step.max()) + 1)
    w1 = leader[step]
    jet = sc.build_path().jet(w1)
    chi = path_angle(jet).chi
    c, s = np.cos(chi), np.sin(chi)
    dx, dy = eta[:, 0] - jet.x, eta[:, 1] - jet.y
    slot = sc.ship(ship).slot
    return np.hypot(c * dx + s * dy - slot[0], -s * dx + c * dy - slot[1])


def time_to_slot(t: np.ndarray, err: np.ndarray, tol: float = SLOT_TOLERANCE) -> float | None:
    """First time after which the error stays within tol to the end of the run (None if never)."""
    if len(err) == 0 or err[-1] > tol:
        return None
    outside = np.nonzero(err > tol)[0]
    return float(t[0]) if len(outside) == 0 else float(t[outside[-1] + 1])


def ship_summary(sc: Scenario, ship: int, step: np.ndarray, t: np.ndarray, eta: np.ndarray,
                 tau: np.ndarray, leader: np.ndarray | None = None, status: str = "ok") -> dict:
    err = formation_error(sc, ship, step, eta, leader)
    tmax = np.abs(tau).max(axis=0) if len(tau) else np.zeros(3)
    ts = time_to_slot(t, err)
    return {
        "ship": ship,
        "time_to_slot_s": ts,
        "final_formation_error_m": float(err[-1]) if len(err) else math.nan,
        "max_formation_error_m": float(err.max()) if len(err) else math.nan,
        "max_abs_tau": [float(x) for x in tmax],
        "status": status,
    }


def format_table(rows: list[dict]) -> str:
    head = f"{'ship':>4}  {'in slot (0.1 m) at':>18}  {'final error':>12}  {'max |X|':>8}  {'max |Y|':>8}  " \
           f"{'max |N|':>8}  status"
    lines = [head, "-" * len(head)]
    for r in rows:
        ts = "never" if r["time_to_slot_s"] is None else f"{r['time_to_slot_s']:.2f} s"
        X, Y, N = r["max_abs_tau"]
        lines.append(f"{r['ship']:>4}  {ts:>18}  {r['final_formation_error_m']:>10.2e} m  {X:>6.2f} N  "
                     f"{Y:>6.2f} N  {N:>5.2f} Nm  {r['status']}")
    return "\n".join(lines)
