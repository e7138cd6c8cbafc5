"""The scenario's words for the sea and the sensors (`[sea]`, `[sea.current]`, `[sea.wind]`,
`[sea.waves]`, `[sensors]`; docs/sea.md) and the models they build (`fleet.sea`).

Without a `[sea]` or `[sensors]` table a scenario is what it was: the paper's constant force b and
exact states. The rules across fields are in `fleet.validation` (`validate_sea`).
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

import numpy as np

from fleet import sea
from fleet.model import SHIP_MODELS
from fleet.spec import Doc, Spec


class CurrentSpec(Spec):
    """The water's velocity: `speed` (m/s) flowing towards `direction_deg` (oceanographic: 0 = flows
    north). Speed and direction each vary as a Gauss-Markov process: `mu` (1/s, its inverse the
    correlation time) and `sigma` (m/s, the stationary standard deviation of the speed);
    `direction_sigma_deg` and `direction_mu` (default: `mu`) for the direction. `shear` (1/s): the
    speed grows by this much per metre to the right of the flow, measured from the origin."""

    speed: Annotated[float, Doc("the current's mean speed", "m/s", also=">= 0", example=0.05)] = 0.0
    direction_deg: Annotated[float, Doc("where the current flows to (oceanographic: 0 = flows north, 90 = east)",
                                        "deg", example=90.0)] = 0.0
    mu: Annotated[float, Doc("the speed's Gauss-Markov rate: its inverse is the correlation time", "1/s",
                             also="in (0, 1/dt]", example=0.01)] = 0.01
    sigma: Annotated[float, Doc("the speed's stationary standard deviation (saturated at 3 sigma)", "m/s",
                                also=">= 0", example=0.01)] = 0.0
    direction_sigma_deg: Annotated[float, Doc("the direction's stationary standard deviation", "deg",
                                              also="in [0, 60] (saturated at 3 sigma)", example=5.0)] = 0.0
    direction_mu: Annotated[float | None, Doc("the direction's Gauss-Markov rate (default: mu)", "1/s",
                                              also="in (0, 1/dt]")] = None
    shear: Annotated[float, Doc("the speed grows by this much per metre to the right of the flow, from the origin",
                                "1/s")] = 0.0


class WindSpec(Spec):
    """Mean wind `speed` (m/s) blowing from `from_deg` (meteorological: 0 = from the north), with a
    Gauss-Markov gust on the speed: `gust_sigma` (m/s, stationary) and `gust_tau` (s, correlation time)."""

    speed: Annotated[float, Doc("the mean wind speed", "m/s", also=">= 0", example=5.0)] = 0.0
    from_deg: Annotated[float, Doc("where the wind blows from (meteorological: 0 = from the north)", "deg",
                                   example=45.0)] = 0.0
    gust_sigma: Annotated[float, Doc("the gust's stationary standard deviation on the speed", "m/s", also=">= 0",
                                     example=1.0)] = 0.0
    gust_tau: Annotated[float, Doc("the gust's correlation time", "s", also=">= timing.dt")] = 10.0


class WaveSpec(Spec):
    """A JONSWAP sea: significant `height` (m), peak `period` (s), coming from `from_deg`
    (meteorological), peak enhancement `gamma` (3.3: the mean JONSWAP)."""

    height: Annotated[float | None, Doc("the significant wave height H_s", "m", also="> 0; needs a period",
                                        example=0.05)] = None
    period: Annotated[float | None, Doc("the peak period T_p", "s", also="> 0, at least 10 plant steps; needs a height",
                                        example=1.5)] = None
    from_deg: Annotated[float, Doc("where the waves come from (meteorological)", "deg")] = 0.0
    gamma: Annotated[float, Doc("JONSWAP peak enhancement (3.3: the mean JONSWAP sea)", also="in [1, 7]")] = (
        sea.JONSWAP_GAMMA)


class SeaSpec(Spec):
    """`seed` seeds every sea process, each on its own stream (`fleet.sea.STREAMS`)."""

    seed: Annotated[int, Doc("seeds every sea process, each on its own stream", also="in [0, 2**63)")] = 0
    current: Annotated[CurrentSpec | None, Doc("the water's velocity (`[sea.current]`)")] = None
    wind: Annotated[WindSpec | None, Doc("the wind (`[sea.wind]`)")] = None
    waves: Annotated[WaveSpec | None, Doc("the first-order wave loads (`[sea.waves]`)")] = None


SIGMAS = ("position_sigma", "heading_sigma", "velocity_sigma", "yaw_rate_sigma")


class ShipSensorSpec(Spec):
    """One ship's own standard deviations (`[[sensors.ships]]`); a field left out is the fleet's."""

    id: Annotated[int, Doc("the ship these standard deviations are for", also="a ship of the scenario, once",
                           example=1)]
    position_sigma: Annotated[float | None, Doc("this ship's position noise (default: the fleet's)", "m",
                                                also=">= 0")] = None
    heading_sigma: Annotated[float | None, Doc("this ship's heading noise (default: the fleet's)", "rad",
                                               also="in [0, pi]")] = None
    velocity_sigma: Annotated[float | None, Doc("this ship's u, v noise (default: the fleet's)", "m/s",
                                                also=">= 0")] = None
    yaw_rate_sigma: Annotated[float | None, Doc("this ship's r noise (default: the fleet's)", "rad/s",
                                                also=">= 0")] = None


class SensorSpec(Spec):
    """What each vessel measures of its ship: Gaussian noise of standard deviation `position_sigma`
    (m, north and east), `heading_sigma` (rad), `velocity_sigma` (m/s, u and v), `yaw_rate_sigma`
    (rad/s), per ship where `ships` says otherwise; sampled at `rate_hz` (none: every plant step;
    otherwise a whole number of steps per sample), and `between` samples "hold" or "dead_reckon".
    `seed` with the ship id seeds each ship's noise."""

    seed: Annotated[int, Doc("with the ship id, seeds each ship's noise", also="in [0, 2**63)")] = 0
    position_sigma: Annotated[float, Doc("position noise, north and east", "m", also=">= 0", example=0.02)] = 0.0
    heading_sigma: Annotated[float, Doc("heading noise", "rad", also="in [0, pi]", example=0.01)] = 0.0
    velocity_sigma: Annotated[float, Doc("surge and sway velocity noise", "m/s", also=">= 0", example=0.005)] = 0.0
    yaw_rate_sigma: Annotated[float, Doc("yaw-rate noise", "rad/s", also=">= 0")] = 0.0
    rate_hz: Annotated[float | None, Doc("measurements per second (none: every plant step)", "Hz",
                                         also="in (0, 1/dt], a whole number of plant steps per sample",
                                         example=10.0)] = None
    between: Annotated[Literal["hold", "dead_reckon"], Doc("what a vessel uses between samples")] = "hold"
    ships: Annotated[list[ShipSensorSpec], Doc("per-ship standard deviations (`[[sensors.ships]]`)")] = []


def current_model(c: CurrentSpec) -> sea.Current:
    dir_mu = c.mu if c.direction_mu is None else c.direction_mu
    return sea.Current(c.speed, math.radians(c.direction_deg), sea.saturated(c.mu, c.sigma),
                       sea.saturated(dir_mu, math.radians(c.direction_sigma_deg)), c.shear)


def gust_model(w: WindSpec) -> sea.GaussMarkov:
    return sea.saturated(1.0 / w.gust_tau, w.gust_sigma)


def wave_model(w: WaveSpec) -> sea.WaveFilter:
    assert w.height is not None and w.period is not None  # validated
    return sea.wave_filter(w.height, w.period, w.gamma)


def sea_models(s: SeaSpec, ship_models: list[str]) -> sea.SeaModels:
    """The sea of a `[sea]` table for ships of these models (one per ship, in order); the models'
    windage and hull data exist (validated)."""
    windage = box = None
    if s.wind is not None:
        ws = [sea.WINDAGE[name] for name in ship_models]
        windage = sea.Windage(*(np.array([getattr(w, f) for w in ws]) for f in ("A_F", "A_L", "L_oa", "c_x", "c_y",
                                                                                "c_n")), source="per ship")
    if s.waves is not None:
        bs = [sea.box_of(SHIP_MODELS[name], sea.BEAM[name]) for name in ship_models]
        box = sea.Box(np.array([b.L for b in bs]), np.array([b.B for b in bs]), np.array([b.T for b in bs]))
    w, v = s.wind, s.waves
    return sea.SeaModels(
        current=None if s.current is None else current_model(s.current),
        wind_speed=0.0 if w is None else w.speed,
        wind_toward=0.0 if w is None else math.radians(w.from_deg + 180.0),
        gust=None if w is None else gust_model(w),
        windage=windage,
        waves=None if v is None else wave_model(v),
        wave_toward=0.0 if v is None else math.radians(v.from_deg + 180.0),
        box=box)


def sample_every(rate_hz: float | None, dt: float) -> float:
    """Plant steps per sample at `rate_hz` (a whole number once validated)."""
    return 1.0 if rate_hz is None else 1.0 / (rate_hz * dt)


def sensor_sigma(s: SensorSpec, name: str, ship_id: int) -> float:
    """One ship's standard deviation `name` (one of `SIGMAS`): its own if it has one, else the fleet's."""
    own = [getattr(o, name) for o in s.ships if o.id == ship_id and getattr(o, name) is not None]
    return own[0] if own else getattr(s, name)


def sensor_model(s: SensorSpec, dt: float, ship_ids: list[int]) -> sea.Sensors:
    """The sensors of these ships (their standard deviations one per ship, in this order)."""
    sig = {name: np.array([sensor_sigma(s, name, sid) for sid in ship_ids]) for name in SIGMAS}
    return sea.Sensors(sig["position_sigma"], sig["heading_sigma"], sig["velocity_sigma"], sig["yaw_rate_sigma"],
                       round(sample_every(s.rate_hz, dt)), s.between == "dead_reckon")
