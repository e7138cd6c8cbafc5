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


SETTLED_SHARE = 0.5  # the settled window: the last half of the run (with noise, "final error" alone says little)


def settled_stats(t: np.ndarray, err: np.ndarray, last_t: float | None = None) -> tuple[float | None, float | None]:
    """(mean, 95th percentile) of a formation error over the settled window, from (1 - SETTLED_SHARE)
    of the run's last time (`last_t`, default t's last) to it; (None, None) for no sample there."""
    if len(t) == 0:
        return None, None
    end = float(t[-1]) if last_t is None else last_t
    x = err[t >= (1.0 - SETTLED_SHARE) * end]
    if len(x) == 0:
        return None, None
    return float(np.mean(x)), float(np.percentile(x, 95.0))


def thrust_applied(sc: Scenario, ship: int, t: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """The thrust the ship actually got for each command: saturated by its thrust limit (the
    scenario's, then each `thrust_limit` fault from the step it lands on), as the plant does."""
    from fleet.faults import ThrustLimitFault

    lim = np.full((len(t), 3), np.inf)
    if sc.ship(ship).thrust_limit is not None:
        lim[:] = sc.ship(ship).thrust_limit
    half = 0.5 * sc.timing.dt
    for f in sorted((f for f in sc.faults if isinstance(f, ThrustLimitFault) and f.ship == ship), key=lambda f: f.t):
        lim[t > f.t - half] = f.limit
    return np.clip(tau, -lim, lim)


AXES = ("X", "Y", "N")  # surge force, sway force, yaw moment: the components of tau


def by_axis(v: np.ndarray) -> dict[str, float]:
    return {a: float(x) for a, x in zip(AXES, v, strict=True)}


def ship_summary(sc: Scenario, ship: int, step: np.ndarray, t: np.ndarray, eta: np.ndarray,
                 cmd_t: np.ndarray, tau: np.ndarray, leader: np.ndarray | None = None, status: str = "ok",
                 status_detail: str = "") -> dict:
    """One row of the run table; thrust is what the ship got (after saturation), not what was asked."""
    err = formation_error(sc, ship, step, eta, leader)
    tau_max = np.abs(thrust_applied(sc, ship, cmd_t, tau)).max(axis=0) if len(tau) else np.zeros(3)
    asked = np.abs(tau).max(axis=0) if len(tau) else np.zeros(3)
    return {
        "ship": ship,
        "status": status,
        "status_detail": status_detail,
        "time_to_slot_s": time_to_slot(t, err),
        "final_formation_error_m": float(err[-1]) if len(err) else None,
        "max_formation_error_m": float(err.max()) if len(err) else None,
        "max_abs_tau": by_axis(tau_max),
        "max_abs_tau_commanded": by_axis(asked),
        "thrust_saturated": bool(np.any(asked > tau_max * (1 + 1e-12))),
    }


MEMBERSHIP_WORDS = {"ok": "member throughout", "no_data": "no states recorded"}  # else the when (detail)


def format_table(rows: list[dict]) -> str:
    """The per-ship table; numbers in %g-style widths so a diverged run still prints a readable row.
    Two questions in two columns: is the ship in formation (within 0.1 m of its slot, from when to
    the end), and was it a member all along (the plant never lost it)."""
    members = [r["status_detail"] if r["status"] in ("lost", "rejoined") and r["status_detail"] else
               MEMBERSHIP_WORDS.get(r["status"], r["status"]) for r in rows]
    notes = ["thrust saturated" if r["thrust_saturated"] else "" for r in rows]
    width = max([len("membership"), *map(len, members)]) if any(notes) else 0
    head = f"{'ship':>4}  {'in formation (0.1 m)':>20}  {'final error':>12}  {'max |X|':>8}  {'max |Y|':>8}  " \
           f"{'max |N|':>8}  {'membership':<{width}}" + ("  notes" if any(notes) else "")
    lines = [head.rstrip(), "-" * len(head.rstrip())]
    for r, member, note in zip(rows, members, notes, strict=True):
        fe = r["final_formation_error_m"]
        ts = "-" if fe is None else "not by the end" if r["time_to_slot_s"] is None else \
            f"from {r['time_to_slot_s']:.2f} s"
        fe_s = "-" if fe is None else f"{fe:.2e} m"
        X, Y, N = (r["max_abs_tau"][a] for a in AXES)
        line = f"{r['ship']:>4}  {ts:>20}  {fe_s:>12}  {X:>6.3g} N  {Y:>6.3g} N  {N:>5.3g} Nm  {member:<{width}}"
        lines.append((line + ("  " + note if note else "")).rstrip())
    return "\n".join(lines)


MEMBERSHIP_EVENTS = {  # strategy -> (the event a member leaves by, the event it comes back by)
    "path_following": ("leader_member_dropped", "leader_member_included"),  # the leader's membership
    "trajectory_tracking": ("member_lost", "member_rejoined"),  # no leader: the plant's
}


def membership(sc: Scenario, events: list, steps: np.ndarray) -> dict[int, np.ndarray]:
    """ship -> whether it is a member at each of `steps`: a member from the start, out from the step of
    the event it leaves by (a killed member, a frozen or silent one the leader dropped), back from the
    step of the one it returns by."""
    steps = np.asarray(steps)
    leave, back = MEMBERSHIP_EVENTS[sc.formation.strategy]
    out = {sid: np.ones(len(steps), dtype=bool) for sid in sc.ship_ids}
    moves = []
    for e in events:
        if e.kind in (leave, back) and e.ship in out and e.step is not None:  # (a rebuilding leader's have none)
            moves.append((e.step, e.kind == back, e.ship))
    for k, up, sid in sorted(moves, key=lambda x: x[0]):  # stable: events of one step in their order
        out[sid][steps >= k] = up
    return out


def composition_error(sc: Scenario, varpi_1: np.ndarray, positions: dict[int, np.ndarray],
                      steps: np.ndarray | None = None, events: list | None = None) -> np.ndarray:
    """The formation's shape whatever the leader does: at each step, the max over pairs of members of
    |(p_i - p_j) - R(chi_1)(eps_f,i - eps_f,j)|. `positions`: ship -> (N, 2) north/east at the same N
    `steps` as varpi_1 (the leader's path parameter there); with the run's `events`, a ship counts
    only while it is a member (`membership`): a dead member leaves the pairs. Zero where fewer than
    two are members (a fleet of one)."""
    ids = sorted(positions)
    members = membership(sc, events, steps) if events is not None and steps is not None else None
    chi = path_angle(sc.build_path().jet(varpi_1)).chi
    c, s = np.cos(chi), np.sin(chi)
    out = np.zeros(len(varpi_1))
    for a, i in enumerate(ids):
        for j in ids[a + 1:]:
            d = np.asarray(positions[i]) - np.asarray(positions[j])
            ds, de = np.subtract(sc.ship(i).slot, sc.ship(j).slot)
            e = np.hypot(d[:, 0] - (c * ds - s * de), d[:, 1] - (s * ds + c * de))
            if members is not None:
                e = np.where(members[i] & members[j], e, 0.0)
            out = np.maximum(out, e)
    return out


def schedule_lag(U: np.ndarray, U_1: float, dt: float) -> np.ndarray:
    """How far (m of path) the leader is behind the paper's leader at each step: int (U_1 - U) dt,
    by the trapezoid rule on the sampled speeds."""
    d = U_1 - np.asarray(U, dtype=float)
    out = np.zeros(len(d))
    if len(d) > 1:
        out[1:] = np.cumsum(0.5 * (d[1:] + d[:-1]) * dt)
    return out


def steady_speed(sc: Scenario, limit: tuple[float, float, float], heading: float) -> float:
    """The surge speed a ship holding `heading` makes when its surge thrust is at `limit[0]` against
    the scenario's disturbance (sway and yaw balanced): the root of X_damping(u) = limit_X + b along
    the heading. What a thrust-limited member can make at most on that leg."""
    from fleet.model import SHIP_MODELS, damping_times

    m = SHIP_MODELS[sc.ships[0].model]
    b = sc.b()
    push = limit[0] + b[0] * np.cos(heading) + b[1] * np.sin(heading)
    if push <= 0:
        return 0.0
    lo, hi = 0.0, 10.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if damping_times(m, mid, 0.0, 0.0, mid, 0.0, 0.0)[0] < push:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def run_leader(sc: Scenario, broadcasts: list, steps: int) -> tuple[np.ndarray, np.ndarray | None]:
    """varpi_1 at steps 0..steps-1 of a run, and U where a leader broadcast it: the formation
    leader's broadcasts under path following, else the paper's leader from the clock (U None).
    Every formation error (report, figure, replay) is measured against this one. Broadcasts are
    read only under path following: in trajectory tracking no leader takes part, and a message on
    its key is nobody's to believe."""
    if broadcasts and sc.path_following:
        return leader_from_broadcasts(sc, broadcasts, steps)
    return leader_track(sc, steps), None


def leader_from_broadcasts(sc: Scenario, msgs: list, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """(varpi_1, U) at steps 0..steps-1 from the leader's broadcasts (path following); a step with
    no broadcast (the leader dead or late) carried forward as the vessels do once the leader is lost:
    the open-loop leader, U* = U_1, from the last broadcast."""
    from fleet.leader import LeaderState, leader_advance, leader_start

    p = sc.leader_params()
    by_step = {x.step: x for x in msgs if 0 <= x.step < steps}
    w, U = np.empty(steps), np.empty(steps)
    st = leader_start(p)
    for k in range(steps):
        x = by_step.get(k)
        if x is not None:
            st = LeaderState(k, x.varpi_1, x.U, x.U_dot, x.U_target)
        elif k > 0:
            st = leader_advance(p, st, p.U_1)
        w[k], U[k] = st.varpi_1, st.U
    return w, U


def limited_members(sc: Scenario) -> dict[int, tuple[float, float, float]]:
    """Each ship's tightest thrust limit over the run (from the scenario and its thrust_limit faults)."""
    from fleet.faults import ThrustLimitFault

    out: dict[int, tuple[float, float, float]] = {}
    for s in sc.ships:
        lims = [tuple(s.thrust_limit)] if s.thrust_limit is not None else []
        lims += [tuple(f.limit) for f in sc.faults if isinstance(f, ThrustLimitFault) and f.ship == s.id]
        if lims:
            out[s.id] = tuple(float(min(v[i] for v in lims)) for i in range(3))
    return out


def formation_report(sc: Scenario, t: np.ndarray, varpi_1: np.ndarray, U: np.ndarray | None,
                     positions: dict[int, np.ndarray], lag: np.ndarray | None = None,
                     steps: np.ndarray | None = None, events: list | None = None) -> dict:
    """The formation as a whole: composition error (of the members, given the run's `events` at
    `steps`), schedule lag, leader speed, the weakest link's
    lag, and for each thrust-limited member whether it can make the slowest speed the leader may
    take ((1 - kappa) U_1 in path following, U_1 in tracking) on the path's headings in this run."""
    U_1 = sc.leader.speed
    pf = sc.path_following
    ce = composition_error(sc, varpi_1, positions, steps, events) if positions else np.zeros(len(varpi_1))
    Us = np.full(len(varpi_1), U_1) if U is None else U
    sl = schedule_lag(Us, U_1, sc.timing.dt)
    chi = path_angle(sc.build_path().jet(varpi_1)).chi if len(varpi_1) else np.zeros(0)
    floor = (1.0 - sc.formation.kappa) * U_1 if pf else U_1
    verdicts = []
    for sid, lim in limited_members(sc).items():
        worst = min((steady_speed(sc, lim, float(c)) for c in np.unique(np.round(chi, 3))), default=U_1)
        verdicts.append({"ship": sid, "limit": list(lim), "speed_at_most_m_s": worst, "needs_m_s": floor,
                         "can_keep_up": bool(worst > floor)})
    quarter = len(ce) - max(1, len(ce) // 4)
    return {
        "strategy": sc.formation.strategy,
        "kappa": sc.formation.kappa if pf else None,
        "leader_speed_min_m_s": float(Us.min()) if len(Us) else U_1,
        "leader_speed_final_m_s": float(Us[-1]) if len(Us) else U_1,
        "schedule_lag_final_m": float(sl[-1]) if len(sl) else 0.0,
        "lag_final": float(lag[-1]) if lag is not None and len(lag) else None,
        "lag_max": float(lag.max()) if lag is not None and len(lag) else None,
        "composition_error_final_m": float(ce[-1]) if len(ce) else None,
        "composition_error_max_last_quarter_m": float(ce[quarter:].max()) if len(ce) else None,
        "composition_error_max_m": float(ce.max()) if len(ce) else None,
        "limited_members": verdicts,
    }


def full_clf(sc: Scenario, V_g: np.ndarray, b_hat: np.ndarray, b_true: np.ndarray, ship: int | None = None
             ) -> np.ndarray:
    """The whole control-loop CLF, eq. (7), at each row: V = V_g + b~^T Gamma^-1 b~ / 2, b~ = b_hat - b.

    V_g = (z_psi^2 + z_nu^T M z_nu)/2 is the part a vessel evaluates and reports (fleet.law.guided_law);
    b_hat (the vessel's estimate) and b (the true disturbance) are both earth-fixed, Gamma is the
    scenario's adaptation gain (of `ship`'s own gains; a ship running the underactuated law reports
    its own V_g and adapts with Gamma_u I, docs/underactuated.md)."""
    bt = np.asarray(b_hat, dtype=float) - np.asarray(b_true, dtype=float)
    if ship is not None and sc.controller_kind(ship) == "guided_underactuated":
        gamma_inv = np.eye(3) / sc.controller_of(ship).ua.Gamma_u
    else:
        gamma_inv = np.linalg.inv(np.array(sc.gains_of(ship).Gamma, dtype=float))
    return np.asarray(V_g, dtype=float) + 0.5 * np.einsum("ni,ij,nj->n", bt, gamma_inv, bt)


# -- a fault study: what one fault did to the formation ------------------------------------------------

FAULT_STUDY_FIELDS = ("fault_t_s", "notice_s", "whole_again_s", "unfaulted_max_error_m", "composition_error_max_m",
                      "leader_speed_min_m_s")
NOTICE_EVENTS = {"ship": "member_lost", "leader": "leader_lost"}  # a fault's target -> the event it is noticed by


def study_fault(sc: Scenario) -> tuple[int, object] | None:
    """(index, fault) of the fault a study measures: the run's first (earliest t, then file order)."""
    if not sc.faults:
        return None
    i = min(range(len(sc.faults)), key=lambda j: (sc.faults[j].t, j))
    return i, sc.faults[i]


def faulted_ships(sc: Scenario) -> set[int]:
    """The ships any fault names (a kill, a freeze, a link or a thrust limit of that ship)."""
    return {s for f in sc.faults if (s := getattr(f, "ship", None)) is not None}


def fault_study(sc: Scenario, steps: np.ndarray, eta: dict[int, np.ndarray], events: list,
                leader: np.ndarray, U: np.ndarray | None = None) -> dict:
    """What the run's first fault did, measured from the step it lands on (`fault_step`) to the end:

    - `fault_t_s`: that step's time;
    - `notice_s`: from it to the event it is noticed by (`member_lost` of its ship; `leader_lost` for
      the leader's process), None if nothing noticed it (a thrust limit, a link fault);
    - `whole_again_s`: from it until every ship is within SLOT_TOLERANCE of its slot for good (0 if
      none left it, None if the run ends with one outside);
    - `unfaulted_max_error_m`: the largest formation error of the ships no fault names (None if there
      are none);
    - `composition_error_max_m`: the largest composition error of the members (`composition_error`);
    - `leader_speed_min_m_s`: the leader's lowest speed (its broadcast U under path following; U_1,
      which the paper's leader keeps, under tracking).

    `eta`: ship -> (N, 3) states at `steps` (every ship at the same steps, in order); `leader`:
    varpi_1 at steps 0..steps[-1] (`run_leader`), `U` the broadcast speed there or None. Every
    field is None in a run without faults."""
    out: dict[str, float | None] = dict.fromkeys(FAULT_STUDY_FIELDS)
    found = study_fault(sc)
    steps = np.asarray(steps)
    if found is None or not len(steps):
        return out
    from fleet.faults import fault_step

    _, f = found
    dt = sc.timing.dt
    k0 = fault_step(f.t, dt)
    t0 = k0 * dt
    out["fault_t_s"] = t0
    target = getattr(f, "target", "ship")
    kind = NOTICE_EVENTS[target]
    ship = getattr(f, "ship", None)
    if target == "leader" or ship is not None:
        noticed = [e.t for e in events if e.kind == kind and (target == "leader" or e.ship == ship)
                   and e.step is not None and e.step >= k0]
        out["notice_s"] = min(noticed) - t0 if noticed else None
    after = steps >= k0
    if not np.any(after):
        return out
    t = steps[after] * dt
    err = {sid: formation_error(sc, sid, steps, eta[sid], leader)[after] for sid in sc.ship_ids}
    whole = time_to_slot(t, np.max(np.stack(list(err.values())), axis=0))
    out["whole_again_s"] = None if whole is None else whole - t0
    others = [sid for sid in sc.ship_ids if sid not in faulted_ships(sc)]
    out["unfaulted_max_error_m"] = max((float(err[s].max()) for s in others), default=None)
    pos = {sid: np.asarray(eta[sid])[:, :2] for sid in sc.ship_ids}
    ce = composition_error(sc, leader[steps], pos, steps, events)
    out["composition_error_max_m"] = float(ce[after].max())
    out["leader_speed_min_m_s"] = float(np.asarray(U)[steps][after].min()) if U is not None else sc.leader.speed
    return out
