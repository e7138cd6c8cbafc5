"""What a run did, computed from ship states and the scenario alone (not from vessel telemetry)."""

from __future__ import annotations

import numpy as np

from fleet.law import leader_step
from fleet.paths import Path, path_angle
from fleet.scenario import Scenario

SLOT_TOLERANCE = 0.1  # m: "in its slot"


def leader_track(sc: Scenario, steps: int) -> np.ndarray:
    """varpi_1 at steps 0..steps-1, by the same RK4 the vessels run, eq. (5)."""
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


def slot_position(path: Path, slot: tuple[float, float], varpi_1: np.ndarray | float) -> tuple:
    """(north, east) of a formation slot eps_f with the leader at varpi_1: p_1 + R(chi_1) eps_f."""
    jl = path.jet(varpi_1)
    chi_1 = path_angle(jl).chi
    c1, s1 = np.cos(chi_1), np.sin(chi_1)
    return jl.x + c1 * slot[0] - s1 * slot[1], jl.y + s1 * slot[0] + c1 * slot[1]


def time_to_slot(t: np.ndarray, err: np.ndarray, tol: float = SLOT_TOLERANCE) -> float | None:
    """First time after which the error stays within tol to the end of the run (None if never)."""
    if len(err) == 0 or err[-1] > tol:
        return None
    outside = np.nonzero(err > tol)[0]
    return float(t[0]) if len(outside) == 0 else float(t[outside[-1] + 1])


def thrust_applied(sc: Scenario, ship: int, t: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """The thrust the ship actually got for each command: saturated by its thrust limit (the
    scenario's, then each `thrust_limit` fault from the step it lands on), as the plant does."""
    from fleet.scenario import ThrustLimitFault

    lim = np.full((len(t), 3), np.inf)
    if sc.ship(ship).thrust_limit is not None:
        lim[:] = sc.ship(ship).thrust_limit
    half = 0.5 * sc.timing.dt
    for f in sorted((f for f in sc.faults if isinstance(f, ThrustLimitFault) and f.ship == ship), key=lambda f: f.t):
        lim[t > f.t - half] = f.limit
    return np.clip(tau, -lim, lim)


def ship_summary(sc: Scenario, ship: int, step: np.ndarray, t: np.ndarray, eta: np.ndarray,
                 cmd_t: np.ndarray, tau: np.ndarray, leader: np.ndarray | None = None, status: str = "ok") -> dict:
    """One row of the run table; thrust is what the ship got (after saturation), not what was asked."""
    err = formation_error(sc, ship, step, eta, leader)
    tau_max = np.abs(thrust_applied(sc, ship, cmd_t, tau)).max(axis=0) if len(tau) else np.zeros(3)
    asked = np.abs(tau).max(axis=0) if len(tau) else np.zeros(3)
    return {
        "ship": ship,
        "time_to_slot_s": time_to_slot(t, err),
        "final_formation_error_m": float(err[-1]) if len(err) else None,
        "max_formation_error_m": float(err.max()) if len(err) else None,
        "max_abs_tau": [float(x) for x in tau_max],
        "max_abs_tau_commanded": [float(x) for x in asked],
        "status": status,
    }


def format_table(rows: list[dict]) -> str:
    """The per-ship table; numbers in %g-style widths so a diverged run still prints a readable row."""
    head = f"{'ship':>4}  {'in slot (0.1 m) at':>18}  {'final error':>12}  {'max |X|':>8}  {'max |Y|':>8}  " \
           f"{'max |N|':>8}  status"
    lines = [head, "-" * len(head)]
    for r in rows:
        ts = "never" if r["time_to_slot_s"] is None else f"{r['time_to_slot_s']:.2f} s"
        fe = r["final_formation_error_m"]
        fe_s = "-" if fe is None else f"{fe:.2e} m"
        X, Y, N = r["max_abs_tau"]
        status = r["status"]
        if any(a > b * (1 + 1e-12) for a, b in zip(r.get("max_abs_tau_commanded", r["max_abs_tau"]),
                                                   r["max_abs_tau"], strict=True)):
            status += " (thrust saturated)"
        lines.append(f"{r['ship']:>4}  {ts:>18}  {fe_s:>12}  {X:>6.3g} N  {Y:>6.3g} N  {N:>5.3g} Nm  {status}")
    return "\n".join(lines)
