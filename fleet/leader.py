"""The formation leader of strategic path following (paper, Section 3), as pure numerics.

The leader's state is the path parameter varpi_1 and its speed U along the path. Each step it takes
every active member's omega~_i = varpi_c,i - varpi_1, slows for the weakest link,

    lag = max_i max(0, -omega~_i),   U* = U_1 (1 - kappa lag / sqrt(lag^2 + Delta_L^2)),

and integrates, with U* held over [t_k, t_k+1] (RK4 at the plant's dt, the two states together),

    varpi_1_dot = U / |p'(varpi_1)|   ((5) with a varying speed),   U_dot = k_L (U* - U).

So U stays in [(1 - kappa) U_1, U_1]: the leader never stops. With kappa = 0 (or no member behind)
U* = U_1 exactly, U stays U_1 to the bit and varpi_1 is the paper's leader, bit for bit.

One implementation, used by the leader node, by the in-process engine and by every vessel for its
own dead-reckoned copy when a leader message is missing.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import NamedTuple

from fleet.messages import SCHEMA_VERSION, Feedback, Leader
from fleet.paths import Path, path_speed

SILENCE_S = 2.0  # simulation s without usable feedback after which a member leaves the membership


@dataclass(frozen=True)
class LeaderParams:
    path: Path
    U_1: float  # nominal speed
    kappa: float  # in [0, 1): U >= (1 - kappa) U_1
    lag_scale: float  # Delta_L
    speed_rate: float  # k_L, 1/s
    dt: float
    varpi_1_0: float = 0.0


class LeaderState(NamedTuple):
    """The virtual leader at one step. U_dot is the left limit k_L (U_target - U): the target held
    over the step that led here; written so, a zero is +0.0."""

    step: int
    varpi_1: float
    U: float
    U_dot: float
    U_target: float


def weakest_lag(omega_tildes: Iterable[float]) -> float:
    """How far the worst member lags behind the leader (0 when none lags, or there is none)."""
    lag = 0.0
    for w in omega_tildes:
        if -w > lag:
            lag = -w
    return lag


def target_speed(p: LeaderParams, lag: float) -> float:
    """U* = U_1 (1 - kappa lambda), lambda = lag / sqrt(lag^2 + Delta_L^2) in [0, 1)."""
    lam = lag / math.sqrt(lag * lag + p.lag_scale * p.lag_scale)
    return p.U_1 * (1.0 - p.kappa * lam)


def leader_rates(p: LeaderParams, varpi_1: float, U: float, U_target: float) -> tuple[float, float]:
    return U / path_speed(p.path.jet(varpi_1)), p.speed_rate * (U_target - U)


def leader_rk4(p: LeaderParams, varpi_1: float, U: float, U_target: float) -> tuple[float, float]:
    """One RK4 step of (varpi_1, U) with U* held; the same operations as the paper's leader step
    (fleet.law.leader_step) when U = U* = U_1."""
    h = p.dt
    w1, u1 = leader_rates(p, varpi_1, U, U_target)
    w2, u2 = leader_rates(p, varpi_1 + 0.5 * h * w1, U + 0.5 * h * u1, U_target)
    w3, u3 = leader_rates(p, varpi_1 + 0.5 * h * w2, U + 0.5 * h * u2, U_target)
    w4, u4 = leader_rates(p, varpi_1 + h * w3, U + h * u3, U_target)
    return (varpi_1 + (h / 6.0) * (w1 + 2.0 * w2 + 2.0 * w3 + w4),
            U + (h / 6.0) * (u1 + 2.0 * u2 + 2.0 * u3 + u4))


def leader_start(p: LeaderParams) -> LeaderState:
    return LeaderState(0, float(p.varpi_1_0), p.U_1, 0.0, p.U_1)


def leader_advance(p: LeaderParams, st: LeaderState, U_target: float) -> LeaderState:
    """The leader one step on, U* = U_target held over the step."""
    w, U = leader_rk4(p, st.varpi_1, st.U, U_target)
    return LeaderState(st.step + 1, w, U, p.speed_rate * (U_target - U), U_target)


def median_rebuild(p: LeaderParams, step: int, copies: list[tuple[float, float]]) -> LeaderState:
    """A restarted leader's state at `step` from the members' own copies (varpi_1, U) of that step:
    the median of each (deterministic; the members, having dead-reckoned the same ODE from the same
    last message, normally agree to the bit)."""
    w = statistics.median(c[0] for c in copies)
    U = statistics.median(c[1] for c in copies)
    return LeaderState(step, float(w), float(U), 0.0, float(U))


@dataclass
class LeaderCore:
    """The leader's bookkeeping with no I/O: state, membership and each member's newest feedback.

    Active members are live vessels that have sent feedback in their current life: a member that
    dies (token gone) or whose lease ran out (frozen) leaves at once, so a dead member never stalls
    the formation; it comes back with its first feedback of a new life. Transitions are returned as
    (kind, ship) for the node to publish as events."""

    p: LeaderParams
    state: LeaderState | None = None  # None: restarted, waiting for the first round of feedback
    live: set[int] = field(default_factory=set)
    members: set[int] = field(default_factory=set)
    # ship -> (step, omega~, varpi_1, U) of its newest feedback
    feedback: dict[int, tuple[int, float, float, float]] = field(default_factory=dict)
    lag: float = 0.0  # the weakest link's lag the last tick used
    used: set[int] = field(default_factory=set)  # the members whose feedback the last tick used

    @classmethod
    def fresh(cls, p: LeaderParams) -> LeaderCore:
        return cls(p, leader_start(p))

    def set_live(self, ship: int, up: bool) -> list[tuple[str, int]]:
        if up:
            self.live.add(ship)
            if ship in self.feedback and ship not in self.members:  # its feedback came before its token
                self.members.add(ship)
                return [("leader_member_included", ship)]
            return []
        self.live.discard(ship)
        self.feedback.pop(ship, None)
        return self.drop(ship)

    def drop(self, ship: int) -> list[tuple[str, int]]:
        """A member leaves (killed, or its lease ran out)."""
        self.feedback.pop(ship, None)
        if ship in self.members:
            self.members.discard(ship)
            return [("leader_member_dropped", ship)]
        return []

    def take(self, ship: int, step: int, omega_tilde: float, varpi_1: float, U: float) -> list[tuple[str, int]]:
        """A member's feedback of `step` (the newest step of that member wins)."""
        old = self.feedback.get(ship)
        if old is not None and old[0] >= step:
            return []
        self.feedback[ship] = (step, omega_tilde, varpi_1, U)
        if ship in self.live and ship not in self.members:
            self.members.add(ship)
            return [("leader_member_included", ship)]
        return []

    def drop_silent(self, silence_s: float = SILENCE_S) -> list[tuple[str, int]]:
        """Members whose newest usable feedback is older than silence_s of simulation time (their
        link lost or out of range) leave the membership, as a dead member does; their next feedback
        takes them back. In simulation time, so both engines drop the same members at the same step."""
        if self.state is None:
            return []
        oldest = self.state.step - int(round(silence_s / self.p.dt))
        out: list[tuple[str, int]] = []
        for s in sorted(self.members):
            if self.feedback.get(s, (-1,))[0] < oldest:
                out += self.drop(s)
        return out

    def tick(self) -> LeaderState:
        """The leader at the next step from the members' newest feedback (a restarted leader first
        rebuilds its state from their copies of the newest step they sent)."""
        fb = {s: self.feedback[s] for s in sorted(self.members) if s in self.feedback}
        self.used = set(fb)
        if self.state is None:
            if not fb:
                raise ValueError("a restarted leader needs one round of feedback before it can tick")
            newest = max(f[0] for f in fb.values())
            self.state = median_rebuild(self.p, newest, [(f[2], f[3]) for f in fb.values() if f[0] == newest])
        lag = weakest_lag(f[1] for f in fb.values())
        U_target = target_speed(self.p, lag) if fb else self.p.U_1
        self.lag = lag
        self.state = leader_advance(self.p, self.state, U_target)
        return self.state

    def message(self) -> Leader:
        """The broadcast of the current step."""
        st = self.state
        assert st is not None
        return Leader(SCHEMA_VERSION, st.step, st.step * self.p.dt, st.varpi_1, st.U, st.U_dot, st.U_target, self.lag,
                      sorted(self.used))

    def take_feedback(self, fb: Feedback) -> list[tuple[str, int]]:
        return self.take(fb.ship, fb.step, fb.omega_tilde, fb.varpi_1, fb.U)
