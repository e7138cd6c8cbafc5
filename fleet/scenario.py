"""What a scenario is: the typed tables of a scenario file (msgspec Structs) and the objects the law,
the leader and the plant are built from (`Scenario.controller`, `leader_params`, `build_path`, `b`).

Its faults are `fleet.faults`; the rules across fields, `fleet.validation`; reading and writing the
TOML text, `fleet.scenario_toml` (`load_scenario`, `parse_scenario`, `scenario_toml`).
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np

from fleet.faults import FaultSpec, fault_step
from fleet.law import Controller, Gains
from fleet.leader import LeaderParams
from fleet.model import SHIP_MODELS, disturbance_from
from fleet.paths import Circle, Path, Sinusoid, StraightLine, WaypointSpline
from fleet.sea_spec import SeaSpec, SensorSpec
from fleet.spec import Mat3, Pos, Spec, Vec2, Vec3


class ScenarioError(ValueError):
    """A scenario file broke a rule; the message names the field and the rule."""


class LinePath(Spec, tag="line", tag_field="kind"):
    origin: Vec2 = (0.0, 0.0)
    heading_deg: float = 90.0


class SinusoidPath(Spec, tag="sinusoid", tag_field="kind"):
    amplitude: float
    wavenumber: Pos
    origin: Vec2 = (0.0, 0.0)
    heading_deg: float = 90.0


class CirclePath(Spec, tag="circle", tag_field="kind"):
    radius: Pos
    center: Vec2 = (0.0, 0.0)
    start_deg: float = 0.0
    clockwise: bool = True


class WaypointPath(Spec, tag="waypoints", tag_field="kind"):
    waypoints: list[Vec2]


PathSpec = LinePath | SinusoidPath | CirclePath | WaypointPath


class LeaderSpec(Spec):
    speed: float  # U_1 > 0
    varpi0: float = 0.0


class GainSpec(Spec):
    k_psi: float = 10.0
    K_nu: Mat3 = ((10.0, 0.0, 0.0), (0.0, 10.0, 0.0), (0.0, 0.0, 10.0))
    Gamma: Mat3 = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    gamma: float = 100.0
    delta_e: float = 1.0
    delta_omega: float = 1.0
    sigma: float = 0.9
    # b_hat under thrust saturation: "none" (the paper's adaptation as printed, the default) or
    # "freeze" (conditional integration: no update over a step the plant clipped on any axis).
    # Without any limit both are one.
    anti_windup: Literal["freeze", "none"] = "none"


class FormationSpec(Spec):
    """The formation-level strategy (paper, Section 3). "trajectory_tracking": the paper's case, the
    virtual leader moves at U_1 whatever happens and every vessel rebuilds it from the clock.
    "path_following": a leader participant slows the virtual leader for the weakest member and
    broadcasts it (docs/strategic_path_following.md)."""

    strategy: Literal["trajectory_tracking", "path_following"] = "trajectory_tracking"
    kappa: float = 0.8  # how much the leader may slow: U >= (1 - kappa) U_1, in [0, 1)
    lag_scale: float = 1.0  # Delta_L, path-parameter units: the lag at which the leader is half-way slowed
    speed_rate: float = 0.5  # k_L, 1/s: how fast U follows its target U*


class CommsSpec(Spec):
    """Links between the leader and the ships: `range` (m) cuts leader <-> ship i while ship i is
    farther than that from the virtual leader's point p_1 (none: unlimited)."""

    range: float | None = None


class DisturbanceSpec(Spec):
    """Either `vector` [b_x, b_y, b_N] (earth-fixed, N and N m) or `magnitude` + `from_deg`."""

    vector: Vec3 | None = None
    magnitude: float | None = None
    from_deg: float | None = None


class TimingSpec(Spec):
    dt: float = 0.01
    duration: float = 200.0
    mode: Literal["lockstep", "realtime"] = "lockstep"
    speed: float = 1.0  # realtime: simulated seconds per wall second
    deadline_ms: float = 500.0  # lockstep: a vessel later than this is marked stale for the step


class ShipSpec(Spec):
    id: int
    slot: Vec2  # eps_f = [along-track, cross-track]
    eta0: Vec3
    nu0: Vec3 = (0.0, 0.0, 0.0)
    model: str = "cybership2"
    thrust_limit: Vec3 | None = None  # |X|, |Y|, |N| bounds; none in the paper's case



class RecordingSpec(Spec):
    chunk_size: int = 262144  # bytes per MCAP chunk: what a recorder killed mid-run can lose at most
    foxglove_hz: float = 10.0  # foxglove.PosesInFrame messages per simulated second (0: none)


class Scenario(Spec):
    name: str
    path: PathSpec
    leader: LeaderSpec
    ships: list[ShipSpec]
    description: str = ""
    gains: GainSpec = GainSpec()
    disturbance: DisturbanceSpec = DisturbanceSpec(vector=(0.0, 0.0, 0.0))
    timing: TimingSpec = TimingSpec()
    lost_command: Literal["zero", "hold"] = "zero"
    faults: list[FaultSpec] = []
    recording: RecordingSpec = RecordingSpec()
    formation: FormationSpec = FormationSpec()
    comms: CommsSpec = CommsSpec()
    sea: SeaSpec | None = None  # none: the paper's idealized sea (the constant force b only)
    sensors: SensorSpec | None = None  # none: every vessel reads its ship's exact state

    @property
    def path_following(self) -> bool:
        return self.formation.strategy == "path_following"

    # Derived objects (pure functions of the fields above).
    @property
    def steps(self) -> int:
        return fault_step(self.timing.duration, self.timing.dt)

    @property
    def ship_ids(self) -> list[int]:
        return [s.id for s in self.ships]

    def ship(self, ship_id: int) -> ShipSpec:
        for s in self.ships:
            if s.id == ship_id:
                return s
        raise KeyError(ship_id)

    def build_path(self) -> Path:
        return build_path(self.path)

    def b(self) -> np.ndarray:
        d = self.disturbance
        if d.vector is not None:
            return np.array(d.vector, dtype=float)
        return disturbance_from(d.magnitude or 0.0, d.from_deg or 0.0)

    def gain_set(self) -> Gains:
        g = self.gains
        return Gains(g.k_psi, g.K_nu, g.Gamma, g.gamma, g.delta_e, g.delta_omega, g.sigma)

    def controller_of(self, ship_id: int) -> Controller:
        """One vessel's guided-law constants (evaluated on floats)."""
        s = self.ship(ship_id)
        return Controller(self.build_path(), self.leader.speed, s.slot, self.gain_set(), SHIP_MODELS[s.model],
                          self.timing.dt, self.leader.varpi0, self.path_following, self.gains.anti_windup == "freeze")

    def leader_params(self) -> LeaderParams:
        """The formation leader's constants (strategic path following)."""
        f = self.formation
        return LeaderParams(self.build_path(), self.leader.speed, f.kappa, f.lag_scale, f.speed_rate, self.timing.dt,
                            self.leader.varpi0)

    def controller(self, ship_ids: list[int] | None = None) -> Controller:
        """The guided-law constants of the given ships (all if None) for batch evaluation, one row each."""
        ids = self.ship_ids if ship_ids is None else ship_ids
        specs = [self.ship(i) for i in ids]
        return Controller(self.build_path(), self.leader.speed, np.array([s.slot for s in specs]),
                          self.gain_set(), SHIP_MODELS[specs[0].model], self.timing.dt, self.leader.varpi0,
                          self.path_following, self.gains.anti_windup == "freeze")


def build_path(spec: PathSpec) -> Path:
    if isinstance(spec, LinePath):
        return StraightLine(spec.origin, math.radians(spec.heading_deg))
    if isinstance(spec, SinusoidPath):
        return Sinusoid(spec.origin, math.radians(spec.heading_deg), spec.amplitude, spec.wavenumber)
    if isinstance(spec, CirclePath):
        return Circle(spec.center, spec.radius, math.radians(spec.start_deg), spec.clockwise)
    return WaypointSpline(np.array(spec.waypoints))

