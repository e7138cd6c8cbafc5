"""What a scenario is: the typed tables of a scenario file (msgspec Structs) and the objects the law,
the leader and the plant are built from (`Scenario.controller`, `leader_params`, `build_path`, `b`).

Its faults are `fleet.faults`; the rules across fields, `fleet.validation`; reading and writing the
TOML text, `fleet.scenario_toml` (`load_scenario`, `parse_scenario`, `scenario_toml`).
"""

from __future__ import annotations

import math
import typing
from typing import Annotated, Literal

import msgspec
import numpy as np

from fleet.faults import FaultSpec, fault_step
from fleet.law import Controller, Gains
from fleet.law_underactuated import UnderactuatedController, UnderactuatedGains
from fleet.leader import LeaderParams
from fleet.model import SHIP_MODELS, disturbance_from
from fleet.paths import Circle, Path, Sinusoid, StraightLine, WaypointSpline
from fleet.sea_spec import SeaSpec, SensorSpec
from fleet.spec import (
    MAX_NAME,
    MAX_SHIPS,
    MAX_STEPS,
    MIN_PATH_SPEED,
    POSITIVE,
    Doc,
    Mat3,
    Pos,
    Range,
    Spec,
    Vec2,
    Vec3,
)


class ScenarioError(ValueError):
    """A scenario file broke a rule; the message names the field and the rule."""


_ORIGIN = Doc("the path's start point p(0), [x north, y east]", "m", example=[0.0, 0.0])
_HEADING = Doc("the direction the path runs, compass (0 = north, 90 = east)", "deg", example=90.0)


class LinePath(Spec, tag="line", tag_field="kind"):
    """A straight line from `origin` along `heading_deg`."""

    origin: Annotated[Vec2, _ORIGIN] = (0.0, 0.0)
    heading_deg: Annotated[float, _HEADING] = 90.0


class SinusoidPath(Spec, tag="sinusoid", tag_field="kind"):
    """A sinusoid about the line from `origin` along `heading_deg`: offset amplitude sin(wavenumber w)."""

    amplitude: Annotated[float, Doc("the offset's amplitude, to port of the direction of travel", "m",
                                    example=10.0)]
    wavenumber: Annotated[Pos, Doc("spatial frequency of the offset", "rad/m", example=0.1)]
    origin: Annotated[Vec2, _ORIGIN] = (0.0, 0.0)
    heading_deg: Annotated[float, _HEADING] = 90.0


class CirclePath(Spec, tag="circle", tag_field="kind"):
    """A circle of `radius` about `center`, starting at compass bearing `start_deg` from the center."""

    radius: Annotated[Pos, Doc("the circle's radius", "m", example=20.0)]
    center: Annotated[Vec2, Doc("the circle's center, [x north, y east]", "m")] = (0.0, 0.0)
    start_deg: Annotated[float, Doc("bearing of the start point from the center (0 = north)", "deg")] = 0.0
    clockwise: Annotated[bool, Doc("seen from above, north up")] = True


class WaypointPath(Spec, tag="waypoints", tag_field="kind"):
    """A C2 spline through the waypoints, in order."""

    waypoints: Annotated[list[Vec2], Doc("the points, [x north, y east] each", "m",
                                         also="at least 3; no two consecutive ones equal",
                                         example=[[0.0, 0.0], [10.0, 10.0], [10.0, 25.0]])]


PathSpec = LinePath | SinusoidPath | CirclePath | WaypointPath


class LeaderSpec(Spec):
    """The virtual leader the formation follows: it moves along the path at `speed`."""

    speed: Annotated[float, Doc("U_1, the virtual leader's speed along the path", "m/s", POSITIVE, example=0.25)]
    varpi0: Annotated[float, Doc("the path parameter the virtual leader starts at", "path parameter")] = 0.0


_DIAG10 = ((10.0, 0.0, 0.0), (0.0, 10.0, 0.0), (0.0, 0.0, 10.0))
_EYE = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


class GainSpec(Spec):
    """The guided law's gains (docs/guided-law.md); the defaults are the paper's."""

    k_psi: Annotated[float, Doc("heading error gain, eq. (12)", "1/s", POSITIVE)] = 10.0
    K_nu: Annotated[Mat3, Doc("velocity error gain, a 3x3 matrix", also="symmetric positive definite")] = _DIAG10
    Gamma: Annotated[Mat3, Doc("adaptation gain of the disturbance estimate b_hat, 3x3",
                               also="symmetric positive definite")] = _EYE
    gamma: Annotated[float, Doc("gain of the collaborator point's update on the path", "1/s", POSITIVE,
                                also="gamma * timing.dt <= 1")] = 100.0
    delta_e: Annotated[float, Doc("lookahead distance of the cross-track steering, eq. (31)", "m", POSITIVE)] = 1.0
    delta_omega: Annotated[float, Doc("scale of the synchronization error in the mediator's speed, eq. (52)",
                                        "path parameter", POSITIVE)] = 1.0
    sigma: Annotated[float, Doc("how far the mediator may slow while its ship is out of synchronization, "
                                "eq. (51)-(52)",
                                rule=Range(0.0, 1.0, high_closed=True))] = 0.9
    anti_windup: Annotated[Literal["freeze", "none"], Doc(
        "b_hat under thrust saturation: \"none\", the paper's adaptation as printed; \"freeze\", no update "
        "over a step the plant clipped on any axis (without a thrust limit both are one)")] = "none"
    # The underactuated controller's (docs/underactuated.md); unset: the values given there.
    heading: Annotated[Literal["course", "course_minus_sideslip", "alos"] | None, Doc(
        "underactuated law: the heading command, \"course\" (eq. (59), psi = chi_d), \"course_minus_sideslip\" "
        "(psi = chi_d - beta, the default) or \"alos\" (psi = chi_d - beta_hat)")] = None
    k_psi_u: Annotated[float | None, Doc("underactuated law: heading error gain about the filtered heading (1.0)",
                                         "1/s", POSITIVE)] = None
    K_u: Annotated[float | None, Doc("underactuated law: surge error gain (100)", "kg/s", POSITIVE)] = None
    K_r: Annotated[float | None, Doc("underactuated law: yaw-rate error gain (100)", "kg m^2/s", POSITIVE)] = None
    Gamma_u: Annotated[float | None, Doc("underactuated law: adaptation gain, times I (25)", rule=POSITIVE)] = None
    observer: Annotated[float | None, Doc("underactuated law: sway-momentum observer gain (0.8)", "1/s",
                                          POSITIVE)] = None
    omega_f: Annotated[float | None, Doc("underactuated law: heading filter natural frequency (1)", "rad/s",
                                         POSITIVE)] = None
    zeta_f: Annotated[float | None, Doc("underactuated law: heading filter relative damping (1)", rule=POSITIVE)] = None
    u_min: Annotated[float | None, Doc("underactuated law: the surge speed below which the sideslip is measured as at "
                                       "u_min (0.1)", "m/s", POSITIVE)] = None
    alos_gain: Annotated[float | None, Doc("underactuated law, \"alos\": adaptation gain of beta_hat (0.05)",
                                           rule=POSITIVE)] = None
    alos_bound: Annotated[float | None, Doc("underactuated law, \"alos\": |beta_hat| bound of the projection (0.35)",
                                            "rad", POSITIVE)] = None


def _optional(tp: object) -> object:
    """A field's type, `None` allowed, its `Doc` kept."""
    if typing.get_origin(tp) is Annotated:
        return Annotated[(typing.get_args(tp)[0] | None, *tp.__metadata__)]
    return tp | None


# A ship's own [ships.gains]: any [gains] field, for that ship only (unset: the scenario's).
GainOverride = msgspec.defstruct(
    "GainOverride", [(name, _optional(tp), None) for name, tp in typing.get_type_hints(
        GainSpec, include_extras=True).items()], bases=(Spec,), module=__name__, kw_only=True)
GainOverride.__doc__ = "A ship's own gains (`[ships.gains]`): any `[gains]` field, for this ship only."


class FormationSpec(Spec):
    """The formation-level strategy (paper, Section 3). "trajectory_tracking": the paper's case, the
    virtual leader moves at U_1 whatever happens and every vessel rebuilds it from the clock.
    "path_following": a leader participant slows the virtual leader for the weakest member and
    broadcasts it (docs/strategic_path_following.md)."""

    strategy: Annotated[Literal["trajectory_tracking", "path_following"], Doc(
        "trajectory_tracking: the paper's case; path_following: a leader process slows for the weakest member"
    )] = "trajectory_tracking"
    kappa: Annotated[float, Doc("how much the leader may slow: U >= (1 - kappa) U_1",
                                rule=Range(0.0, 1.0, low_closed=True, why="(the leader never stops)"))] = 0.8
    lag_scale: Annotated[float, Doc("Delta_L, the lag at which the leader is half-way slowed", "path parameter",
                                    POSITIVE)] = 1.0
    speed_rate: Annotated[float, Doc("k_L, how fast U follows its target U*", "1/s", POSITIVE,
                                     also="speed_rate * timing.dt <= 1")] = 0.5


class CommsSpec(Spec):
    """Links between the leader and the ships: `range` (m) cuts leader <-> ship i while ship i is
    farther than that from the virtual leader's point p_1 (none: unlimited)."""

    range: Annotated[float | None, Doc("leader <-> ship i links are cut while ship i is farther than this from "
                                       "the virtual leader's point p_1; left out: unlimited", "m", POSITIVE,
                                       example=3.5)] = None


class DisturbanceSpec(Spec):
    """The constant earth-fixed environmental force: either `vector` [b_x, b_y, b_N] or `magnitude` +
    `from_deg`."""

    vector: Annotated[Vec3 | None, Doc("[b_x, b_y, b_N], earth-fixed", "N, N, N m",
                                       also="either `vector` or both `magnitude` and `from_deg`",
                                       example=[0.0, 0.0, 0.0])] = None
    magnitude: Annotated[float | None, Doc("the force's size", "N", example=1.0)] = None
    from_deg: Annotated[float | None, Doc("where it comes FROM, compass (0: from the north, pushes south)", "deg",
                                          example=0.0)] = None


class TimingSpec(Spec):
    """The step and the clock."""

    dt: Annotated[float, Doc("the step: the plant integrates, every vessel answers once per step", "s",
                             POSITIVE)] = 0.01
    duration: Annotated[float, Doc("simulated time of the run", "s", POSITIVE,
                                   also=f"a whole multiple of dt, 1 to {MAX_STEPS:,} steps")] = 200.0
    mode: Annotated[Literal["lockstep", "realtime"], Doc(
        "lockstep: the plant waits for every answer (deterministic); realtime: it steps on the wall clock"
    )] = "lockstep"
    speed: Annotated[float, Doc("realtime: simulated seconds per wall second", "s/s", POSITIVE)] = 1.0
    deadline_ms: Annotated[float, Doc("lockstep: a vessel later than this is marked stale for the step", "ms",
                                      POSITIVE)] = 500.0


class ShipSpec(Spec):
    """One ship of the formation (`[[ships]]`, any number)."""

    id: Annotated[int, Doc("the ship's id in keys, faults and reports", rule=Range(0, low_closed=True),
                           also="unique", example=1)]
    slot: Annotated[Vec2, Doc("eps_f, the formation slot: [along-track, cross-track] from the virtual leader, "
                              "cross-track > 0 is starboard", "m", also="no two ships' slots equal",
                              example=[-2.0, -2.0])]
    eta0: Annotated[Vec3, Doc("the start pose [x north, y east, psi]", "m, m, rad", example=[3.0, -7.0, 0.3])]
    nu0: Annotated[Vec3, Doc("the start velocity [u, v, r] in the body frame", "m/s, m/s, rad/s")] = (0.0, 0.0, 0.0)
    model: Annotated[str, Doc("the ship model", also="a known model (cybership2, otter)")] = (
        "cybership2")
    thrust_limit: Annotated[Vec3 | None, Doc("saturation bounds [|X|, |Y|, |N|]; left out: none (the paper's case)",
                                             "N, N, N m", Range(0.0, each="axis limit"),
                                             example=[2.0, 2.0, 2.0])] = None
    controller: Annotated[str | None, Doc(
        "the law its vessel runs: \"guided\" (fully actuated), \"guided_underactuated\", a plug-in "
        "\"package.module:Factory\" or \"file.py:Factory\" (a path relative to the scenario file; "
        "docs/plugins.md), or \"external\" (a program of your own speaks the wire contract: `command`); "
        "left out: \"guided\" for a hull with a sway actuator, else underactuated",
        also="a hull without sway actuator cannot run \"guided\"; a plug-in's module or file, and its "
             "factory, are checked when the scenario file is loaded to run")] = None
    command: Annotated[list[str] | None, Doc(
        "controller \"external\": the program `fleet run` starts for this ship, with its arguments (run in "
        "the scenario file's directory; $FLEET_HUB, $FLEET_RUN, $FLEET_SHIP and $FLEET_CREDENTIALS tell it "
        "where and who it is; docs/plugins.md); left out: you start it yourself",
        example=["python3", "foreign_controller.py"])] = None
    gains: Annotated[GainOverride | None, Doc("this ship's own values of any [gains] field (`[ships.gains]`)")] = None


class RecordingSpec(Spec):
    """How the recorder writes `run.mcap`."""

    chunk_size: Annotated[int, Doc("bytes per MCAP chunk: what a recorder killed mid-run can lose at most", "bytes",
                                   Range(1024, low_closed=True, unit_word="bytes"))] = 262144
    foxglove_hz: Annotated[float, Doc("Foxglove pose messages per simulated second (0: none)", "1/s",
                                      Range(0.0, low_closed=True))] = 10.0
    guidance_every: Annotated[int, Doc("the guidance telemetry recorded at the steps k with k % guidance_every == 0 "
                                       "(states, commands and the rest at every step; 1: every step)", "steps",
                                       Range(1, low_closed=True, unit_word="steps"))] = 1


class Scenario(Spec):
    """A scenario file: the top-level fields and tables."""

    name: Annotated[str, Doc("the run's name (its directory and key prefix)",
                             also=f"1 to {MAX_NAME} letters, digits, '.', '_', '-'; starts with a letter or digit; "
                                  "no '..'",
                             example="my_run")]
    path: Annotated[PathSpec, Doc("the path the formation follows (`[path]`, by `kind`)",
                                  also=f"regular: |p'| >= {MIN_PATH_SPEED} wherever the leader may go "
                                       "(assumption A.1)")]
    leader: Annotated[LeaderSpec, Doc("the virtual leader (`[leader]`)")]
    ships: Annotated[list[ShipSpec], Doc("the ships (`[[ships]]`)", also=f"1 to {MAX_SHIPS} ships")]
    description: Annotated[str, Doc("one line saying what the scenario shows (`fleet scenarios` lists it)")] = ""
    gains: Annotated[GainSpec, Doc("the law's gains (`[gains]`)")] = GainSpec()
    disturbance: Annotated[DisturbanceSpec, Doc("the environmental force (`[disturbance]`)")] = DisturbanceSpec(
        vector=(0.0, 0.0, 0.0))
    timing: Annotated[TimingSpec, Doc("the clock (`[timing]`)")] = TimingSpec()
    lost_command: Annotated[Literal["zero", "hold"], Doc(
        "what a lost member's ship gets: zero thrust, or hold its last command")] = "zero"
    faults: Annotated[list[FaultSpec], Doc("faults to inject (`[[faults]]`, by `kind`)")] = []
    recording: Annotated[RecordingSpec, Doc("the recording (`[recording]`)")] = RecordingSpec()
    formation: Annotated[FormationSpec, Doc("the formation strategy (`[formation]`)")] = FormationSpec()
    comms: Annotated[CommsSpec, Doc("the leader's links (`[comms]`)")] = CommsSpec()
    sea: Annotated[SeaSpec | None, Doc("the sea: current, wind, waves (`[sea]`, docs/sea.md); none: the constant "
                                       "force b only")] = None
    sensors: Annotated[SensorSpec | None, Doc("what each vessel measures (`[sensors]`, docs/sea.md); none: its "
                                              "ship's exact state")] = None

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

    def gains_of(self, ship_id: int | None = None) -> GainSpec:
        """The [gains] a ship runs with: the scenario's, with the ship's own [ships.gains] over them."""
        own = None if ship_id is None else self.ship(ship_id).gains
        if own is None:
            return self.gains
        return msgspec.structs.replace(self.gains, **{k: v for k, v in msgspec.structs.asdict(own).items()
                                                      if v is not None})

    def gain_set(self, ship_id: int | None = None) -> Gains:
        g = self.gains_of(ship_id)
        return Gains(g.k_psi, g.K_nu, g.Gamma, g.gamma, g.delta_e, g.delta_omega, g.sigma)

    def controller_kind(self, ship_id: int) -> str:
        """The built-in law a ship's vessel runs: "guided" or "guided_underactuated" (for a plug-in's
        ship, the law whose guidance it evaluates alongside the plug-in: the hull's default)."""
        s = self.ship(ship_id)
        if s.controller in ("guided", "guided_underactuated"):
            return s.controller
        return "guided" if SHIP_MODELS[s.model].sway_actuated else "guided_underactuated"

    def controller_name(self, ship_id: int) -> str:
        """What answers for a ship, as the report names it: the built-in law, the plug-in's spec, "external"."""
        c = self.ship(ship_id).controller
        return c if c is not None and c not in ("guided", "guided_underactuated") else self.controller_kind(ship_id)

    def plugin_of(self, ship_id: int) -> str | None:
        """The plug-in controller spec a ship runs (docs/plugins.md), or None."""
        c = self.ship(ship_id).controller
        return c if c not in (None, "guided", "guided_underactuated", "external") else None

    def external(self, ship_id: int) -> bool:
        """Whether a program of the user's own answers for this ship (controller "external")."""
        return self.ship(ship_id).controller == "external"

    @property
    def homogeneous(self) -> bool:
        """Every ship the same hull, the fully actuated law, the scenario's gains: one batch of rows."""
        return (len({s.model for s in self.ships}) == 1 and all(s.gains is None for s in self.ships)
                and all(self.controller_kind(s.id) == "guided" and s.controller in (None, "guided")
                        for s in self.ships))

    def controller_of(self, ship_id: int) -> Controller | UnderactuatedController:
        """One vessel's law constants (evaluated on floats)."""
        s = self.ship(ship_id)
        ctl = Controller(self.build_path(), self.leader.speed, s.slot, self.gain_set(ship_id), SHIP_MODELS[s.model],
                         self.timing.dt, self.leader.varpi0, self.path_following,
                         self.gains_of(ship_id).anti_windup == "freeze")
        if self.controller_kind(ship_id) == "guided":
            return ctl
        return UnderactuatedController.of(ctl, underactuated_gains(self.gains_of(ship_id)))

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


def underactuated_gains(g: GainSpec) -> UnderactuatedGains:
    """The underactuated controller's gains: the [gains] fields set, the design's values for the rest."""
    given = {f: getattr(g, f) for f in UnderactuatedGains.__dataclass_fields__ if getattr(g, f, None) is not None}
    return UnderactuatedGains(**given)


def build_path(spec: PathSpec) -> Path:
    if isinstance(spec, LinePath):
        return StraightLine(spec.origin, math.radians(spec.heading_deg))
    if isinstance(spec, SinusoidPath):
        return Sinusoid(spec.origin, math.radians(spec.heading_deg), spec.amplitude, spec.wavenumber)
    if isinstance(spec, CirclePath):
        return Circle(spec.center, spec.radius, math.radians(spec.start_deg), spec.clockwise)
    return WaypointSpline(np.array(spec.waypoints))

