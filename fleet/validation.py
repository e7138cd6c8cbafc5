"""The rules of a scenario that its types cannot say, each failure naming the field and the rule it
broke (``$.gains.sigma: must be in (0, 1], got 1.5``), and the one rule for a run's name. A field's
own bounds are in its annotation (`fleet.spec.Range`, applied here by `rule_problems`); the rules
across fields are the code below, and each is said in words in its field's `Doc.also`.

`validate` is called on every decoded scenario (`fleet.scenario_toml.parse_scenario`, a sweep's drawn
runs, the command line's overrides) before anything runs.
"""

from __future__ import annotations

import math

import msgspec
import numpy as np

from fleet import sea
from fleet.faults import (
    COORDINATION_LINK_FAULTS,
    PROCESS_FAULT_KINDS,
    KillFault,
    MeasurementDropoutFault,
    RestartFault,
    fault_step,
)
from fleet.model import SHIP_MODELS
from fleet.paths import path_angle
from fleet.plugins import EXTERNAL, spec_problem
from fleet.scenario import GainSpec, Scenario, ScenarioError, WaypointPath
from fleet.sea_spec import SIGMAS, sample_every
from fleet.spec import MAX_NAME, MAX_SHIPS, MAX_STEPS, MIN_PATH_SPEED, Mat3, rule_problems

MAX_MAGNITUDE = 1e9  # any number in a scenario (m, s, N, gains): beyond this it is a typo, not a ship
SAME_SLOT_TOLERANCE = 1e-9  # m: two slots closer than this in both coordinates are one slot
NAME_CHARS = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789._-")


# Physical ranges (docs/security.md says why): what no scenario of these hulls can mean beyond them,
# each checked with the field's name before any step is taken.
DT_RANGE_S = (1e-4, 1.0)  # a step shorter than 0.1 ms resolves nothing the hull does; longer than 1 s
# holds tau over most of the hull's fastest time constant (yaw, m_33/|N_r| = 1.45 s for Cybership II)
MAX_SPEED_M_S = 5.0  # leader speed and initial |u|, |v|: a Froude number of 1.4 for the 1.255 m hull
MAX_YAW_RATE = 10.0  # rad/s, initial |r|
MAX_POSITION_M = 1e5  # |x|, |y| of starts, path origins, centres, radii and waypoints: a 100 km sea
MAX_SLOT_M = 1e3  # each component of a formation slot, measured from the virtual leader


def _within(field: str, value: float, most: float, unit: str) -> None:
    if not abs(value) <= most:
        _fail(field, f"must be within +-{most:g} {unit} (a physical range, docs/security.md), got {value:g}")


def _physical(sc: Scenario) -> None:
    """The physical ranges above, field by field."""
    lo, hi = DT_RANGE_S
    if not lo <= sc.timing.dt <= hi:
        _fail("timing.dt", f"must be {lo:g} to {hi:g} s (a physical range, docs/security.md), got {sc.timing.dt:g}")
    _within("leader.speed", sc.leader.speed, MAX_SPEED_M_S, "m/s")
    path = sc.path
    for name in ("origin", "center"):
        for k, v in enumerate(getattr(path, name, ()) or ()):
            _within(f"path.{name}[{k}]", v, MAX_POSITION_M, "m")
    for name in ("radius", "amplitude"):
        if hasattr(path, name):
            _within(f"path.{name}", getattr(path, name), MAX_POSITION_M, "m")
    for j, w in enumerate(getattr(path, "waypoints", ()) or ()):
        for k, v in enumerate(w):
            _within(f"path.waypoints[{j}][{k}]", v, MAX_POSITION_M, "m")
    for i, s in enumerate(sc.ships):
        for k, v in enumerate(s.slot):
            _within(f"ships[{i}].slot[{k}]", v, MAX_SLOT_M, "m")
        for k in (0, 1):
            _within(f"ships[{i}].eta0[{k}]", s.eta0[k], MAX_POSITION_M, "m")
            _within(f"ships[{i}].nu0[{k}]", s.nu0[k], MAX_SPEED_M_S, "m/s")
        _within(f"ships[{i}].nu0[2]", s.nu0[2], MAX_YAW_RATE, "rad/s")


def _fail(field: str, rule: str) -> None:
    raise ScenarioError(f"$.{field}: {rule}")


def _spd(field: str, m: Mat3) -> None:
    a = np.array(m, dtype=float)
    if not np.allclose(a, a.T, rtol=0, atol=1e-12):
        _fail(field, "must be symmetric")
    if np.linalg.eigvalsh(a).min() <= 0:
        _fail(field, f"must be positive definite (smallest eigenvalue {np.linalg.eigvalsh(a).min():.3g})")


def name_problem(name: str) -> str | None:
    """Why `name` cannot name a run (it becomes a directory and a Zenoh key chunk), or None.

    One rule for scenario names and --run-name: 1-64 of letters, digits, '.', '_', '-', starting
    with a letter or digit, no '..': no path separators, wildcards, key-expression or control
    characters, so a run never reaches outside its output directory nor another run's keys."""
    if not 1 <= len(name) <= MAX_NAME:
        return f"must be 1 to {MAX_NAME} characters, got {len(name)}"
    bad = sorted(set(name) - NAME_CHARS)
    if bad:
        return f"may hold only letters, digits, '.', '_' and '-'; got {''.join(bad)!r} in {name!r}"
    if not name[0].isalnum():
        return f"must start with a letter or digit, got {name!r}"
    if ".." in name:
        return f"must not contain '..', got {name!r}"
    return None


def first_duplicate_slot(slots: list[tuple[float, float]], tol: float = SAME_SLOT_TOLERANCE) -> tuple[int, int] | None:
    """(i, j), j < i, of the first slot within `tol` of an earlier one in both coordinates, or None.
    O(n): slots are binned on a grid of cell `tol`, so a neighbour can only be in the 3x3 cells around."""
    cells: dict[tuple[int, int], list[int]] = {}
    for i, (x, y) in enumerate(slots):
        cx, cy = math.floor(x / tol), math.floor(y / tol)
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                for j in cells.get((cx + dx, cy + dy), ()):
                    if abs(slots[j][0] - x) <= tol and abs(slots[j][1] - y) <= tol:
                        return i, j
        cells.setdefault((cx, cy), []).append(i)
    return None


def _finite_numbers(value: object, field: str) -> None:
    """Every float anywhere in the scenario is finite and of sane magnitude (TOML admits nan and inf)."""
    if isinstance(value, float):
        if not (math.isfinite(value) and abs(value) <= MAX_MAGNITUDE):
            _fail(field, f"must be a finite number of magnitude <= {MAX_MAGNITUDE:g}, got {value}")
    elif isinstance(value, msgspec.Struct):
        for name in value.__struct_fields__:
            _finite_numbers(getattr(value, name), f"{field}.{name}" if field else name)
    elif isinstance(value, list | tuple):
        for i, v in enumerate(value):
            _finite_numbers(v, f"{field}[{i}]")


def validate(sc: Scenario) -> Scenario:
    """Rules across fields that the types cannot say. Raises ScenarioError naming the field."""
    _finite_numbers(sc, "")
    for field, problem in rule_problems(sc):  # each field's own rule, from its annotation (fleet.spec.Doc)
        _fail(field, problem)
    g = sc.gains
    _spd("gains.K_nu", g.K_nu)
    _spd("gains.Gamma", g.Gamma)
    t = sc.timing
    _physical(sc)
    n = t.duration / t.dt
    if abs(n - round(n)) > 1e-6 * max(1.0, n):
        _fail("timing.duration", f"must be a whole multiple of timing.dt = {t.dt}, got {t.duration}")
    if not (1 <= round(n) <= MAX_STEPS):
        _fail("timing.duration", f"must be 1 to {MAX_STEPS:,} steps of timing.dt = {t.dt}, got {round(n):,}")
    if g.gamma * t.dt > 1.0:
        _fail("gains.gamma", f"gamma * dt must be <= 1 for the sampled collaborator update, got {g.gamma * t.dt}")
    problem = name_problem(sc.name)
    if problem:
        _fail("name", problem)
    if not sc.ships:
        _fail("ships", "needs at least one ship")
    if len(sc.ships) > MAX_SHIPS:
        _fail("ships", f"at most {MAX_SHIPS} ships, got {len(sc.ships)}")
    first_of: dict[int, int] = {}
    for i, s in enumerate(sc.ships):
        if s.id in first_of:
            _fail(f"ships[{i}].id", f"ship ids must be unique, {s.id} is also ships[{first_of[s.id]}].id")
        first_of[s.id] = i
        if s.model not in SHIP_MODELS:
            _fail(f"ships[{i}].model", f"unknown ship model {s.model!r} (known: {', '.join(SHIP_MODELS)})")
        if s.gains is not None:
            _validate_gains(sc, f"ships[{i}].gains", sc.gains_of(s.id))
        if s.controller is not None and spec_problem(s.controller):
            _fail(f"ships[{i}].controller", spec_problem(s.controller))
        if s.command is not None and s.controller != EXTERNAL:
            _fail(f"ships[{i}].command", "only a ship whose controller is \"external\" has a command")
        if s.command is not None and not (s.command and all(s.command)):
            _fail(f"ships[{i}].command", "must name a program, and no argument may be empty")
        if s.controller == EXTERNAL and sc.path_following:
            _fail(f"ships[{i}].controller", "an external controller takes part in trajectory tracking only "
                                            "(formation.strategy = \"path_following\" asks its vessel for "
                                            "feedback to the leader)")
        if s.controller == "guided" and not SHIP_MODELS[s.model].sway_actuated:
            _fail(f"ships[{i}].controller", f"the fully actuated law asks for a sway force the {s.model} hull cannot "
                                            "make: use \"guided_underactuated\"")
    dup = first_duplicate_slot([tuple(s.slot) for s in sc.ships])
    if dup is not None:
        _fail(f"ships[{dup[0]}].slot", f"no two formation slots may be equal (same as ships[{dup[1]}], "
                                       f"within {SAME_SLOT_TOLERANCE:g} m)")
    d = sc.disturbance
    if d.vector is None and (d.magnitude is None or d.from_deg is None):
        _fail("disturbance", "give either `vector` or both `magnitude` and `from_deg`")
    if d.vector is not None and (d.magnitude is not None or d.from_deg is not None):
        _fail("disturbance", "give either `vector` or `magnitude` + `from_deg`, not both")
    if isinstance(sc.path, WaypointPath):
        if len(sc.path.waypoints) < 3:
            _fail("path.waypoints", f"a C2 spline needs at least 3 waypoints, got {len(sc.path.waypoints)}")
        w = np.array(sc.path.waypoints)
        if np.any(np.linalg.norm(np.diff(w, axis=0), axis=1) <= 0):
            _fail("path.waypoints", "two consecutive waypoints coincide")
    path = sc.build_path()
    # A.1: |p'| bounded away from zero over everything the leader and the collaborators may visit.
    reach = sc.leader.speed * t.duration
    ws = np.linspace(sc.leader.varpi0 - 100.0, sc.leader.varpi0 + 10 * reach + 100.0, 20001)
    speed = path_angle(path.jet(ws)).speed
    if not np.all(np.isfinite(speed)) or speed.min() < MIN_PATH_SPEED:
        _fail("path", f"|p'| must stay >= {MIN_PATH_SPEED} (regular parameterization, A.1); "
                      f"min {speed.min():.3g} at varpi = {ws[np.argmin(speed)]:.3g}")
    fm = sc.formation
    if fm.speed_rate * t.dt > 1.0:
        _fail("formation.speed_rate",
              f"speed_rate * dt must be <= 1 for the sampled leader, got {fm.speed_rate * t.dt}")
    _validate_faults(sc)
    validate_sea(sc)
    return sc


def _validate_gains(sc: Scenario, where: str, g: GainSpec) -> None:
    """The rules of a ship's own gains (the scenario's with its [ships.gains] over them); `where` names them."""
    for field, problem in rule_problems(g, where):
        _fail(field, problem)
    _spd(f"{where}.K_nu", g.K_nu)
    _spd(f"{where}.Gamma", g.Gamma)
    if g.gamma * sc.timing.dt > 1.0:
        _fail(f"{where}.gamma",
              f"gamma * dt must be <= 1 for the sampled collaborator update, got {g.gamma * sc.timing.dt}")


def _validate_faults(sc: Scenario) -> None:
    ids = set(sc.ship_ids)
    killed: dict[int | str, float] = {}
    for idx, f in sorted(enumerate(sc.faults), key=lambda x: x[1].t):
        where = f"faults[{idx}]"
        if not (0.0 <= f.t < sc.timing.duration):
            _fail(f"{where}.t", f"must be within the run [0, {sc.timing.duration}), got {f.t}")
        ship = getattr(f, "ship", None)
        target = getattr(f, "target", "ship")
        if isinstance(f, PROCESS_FAULT_KINDS):
            if target == "ship" and ship is None:
                _fail(f"{where}.ship", f"a {f.__struct_config__.tag} of a ship needs `ship` (or target = \"leader\")")
            if target == "leader" and ship is not None:
                _fail(f"{where}.ship", "a fault with target = \"leader\" takes no `ship`")
            if target == "leader" and not sc.path_following:
                _fail(f"{where}.target", "there is no leader process unless [formation] strategy = \"path_following\"")
            if target == "leader":
                ship = "leader"  # type: ignore[assignment]  # kill/restart pairing below
        if ship is not None and ship != "leader" and ship not in ids:
            _fail(f"{where}.ship", f"no ship with id {ship} (ships: {sorted(ids)})")
        who = "the leader" if ship == "leader" else f"ship {ship}"
        if isinstance(f, KillFault):
            if ship in killed:
                _fail(f"{where}", f"{who} is killed twice without a restart in between")
            killed[ship] = f.t
        if isinstance(f, RestartFault):
            if ship not in killed:
                _fail(f"{where}", f"restart of {who} without an earlier kill")
            del killed[ship]
        if isinstance(f, COORDINATION_LINK_FAULTS) and not sc.path_following:
            _fail(f"{where}.kind", f"{f.__struct_config__.tag} acts on the leader's links: there are none unless "
                                   "[formation] strategy = \"path_following\"")


MAX_SEED = 2**63  # seeds are non-negative integers below this
MAX_DIRECTION_SIGMA_DEG = 60.0  # saturated at 3 sigma: never more than half a turn from the mean
MIN_WAVE_SAMPLES = 10  # plant steps per wave period at least
JONSWAP_GAMMA_RANGE = (1.0, 7.0)  # DNV-RP-C205: the peak enhancement lies in this range


def _positive(field: str, value: float) -> None:
    if not (value > 0 and math.isfinite(value)):
        _fail(field, f"must be > 0, got {value}")


def _non_negative(field: str, value: float) -> None:
    if not value >= 0:
        _fail(field, f"must be >= 0, got {value}")


def _seed(field: str, value: int) -> None:
    if not 0 <= value < MAX_SEED:
        _fail(field, f"must be an integer in [0, 2**63), got {value}")


def _rate(field: str, mu: float, dt: float) -> None:
    """A Gauss-Markov rate: > 0, and its correlation time 1/mu no shorter than one plant step."""
    if not (0.0 < mu <= 1.0 / dt):
        _fail(field, f"must be in (0, 1/dt = {1.0 / dt:g}] 1/s (correlation time 1/mu of at least one step), got {mu}")


def validate_sea(sc: Scenario) -> None:
    """The rules of `[sea]`, `[sensors]` and the measurement dropouts (docs/sea.md), each naming its field."""
    dt = sc.timing.dt
    s = sc.sea
    if s is not None:
        _seed("sea.seed", s.seed)
        if (c := s.current) is not None:
            _non_negative("sea.current.speed", c.speed)
            _rate("sea.current.mu", c.mu, dt)
            _non_negative("sea.current.sigma", c.sigma)
            _non_negative("sea.current.direction_sigma_deg", c.direction_sigma_deg)
            if c.direction_sigma_deg > MAX_DIRECTION_SIGMA_DEG:
                _fail("sea.current.direction_sigma_deg",
                      f"must be <= {MAX_DIRECTION_SIGMA_DEG:g} (saturated at {sea.SATURATION_SIGMAS:g} sigma), "
                      f"got {c.direction_sigma_deg}")
            if c.direction_mu is not None:
                _rate("sea.current.direction_mu", c.direction_mu, dt)
        if (w := s.wind) is not None:
            _non_negative("sea.wind.speed", w.speed)
            _non_negative("sea.wind.gust_sigma", w.gust_sigma)
            if not w.gust_tau >= dt:
                _fail("sea.wind.gust_tau", f"must be >= timing.dt = {dt} s, got {w.gust_tau}")
            for i, ship in enumerate(sc.ships):
                if ship.model not in sea.WINDAGE:
                    _fail(f"ships[{i}].model", f"no windage data for model {ship.model!r} ([sea.wind] needs its "
                                               f"areas; known: {', '.join(sea.WINDAGE)})")
        if (v := s.waves) is not None:
            if v.height is None:
                _fail("sea.waves.height", "[sea.waves] needs a significant height (m)")
            if v.period is None:
                _fail("sea.waves.period", "a wave height needs a peak period (s)")
            _positive("sea.waves.height", v.height)
            _positive("sea.waves.period", v.period)
            if v.period < MIN_WAVE_SAMPLES * dt:
                _fail("sea.waves.period", f"must be >= {MIN_WAVE_SAMPLES} plant steps ({MIN_WAVE_SAMPLES * dt:g} s), "
                                          f"got {v.period}")
            lo, hi = JONSWAP_GAMMA_RANGE
            if not lo <= v.gamma <= hi:
                _fail("sea.waves.gamma", f"must be in [{lo:g}, {hi:g}], got {v.gamma}")
            for i, ship in enumerate(sc.ships):
                if ship.model not in sea.BEAM:
                    _fail(f"ships[{i}].model", f"no hull dimensions for model {ship.model!r} ([sea.waves] needs its "
                                               f"beam; known: {', '.join(sea.BEAM)})")
    n = sc.sensors
    if n is not None:
        _seed("sensors.seed", n.seed)
        own: dict[int, int] = {}
        for where, values in [("sensors", n)] + [(f"sensors.ships[{i}]", o) for i, o in enumerate(n.ships)]:
            for name in SIGMAS:
                v = getattr(values, name)
                if v is not None:
                    _non_negative(f"{where}.{name}", v)
            if values.heading_sigma is not None and values.heading_sigma > math.pi:
                _fail(f"{where}.heading_sigma", f"must be <= pi rad, got {values.heading_sigma}")
        for i, o in enumerate(n.ships):
            if o.id not in sc.ship_ids:
                _fail(f"sensors.ships[{i}].id", f"no ship with id {o.id} (ships: {sorted(sc.ship_ids)})")
            if o.id in own:
                _fail(f"sensors.ships[{i}].id", f"ship {o.id} is also sensors.ships[{own[o.id]}]")
            own[o.id] = i
        if n.rate_hz is not None:
            if not 0.0 < n.rate_hz <= 1.0 / dt:
                _fail("sensors.rate_hz", f"must be in (0, 1/dt = {1.0 / dt:g}] Hz, got {n.rate_hz}")
            every = sample_every(n.rate_hz, dt)
            if abs(every - round(every)) > 1e-6 * every:
                _fail("sensors.rate_hz", f"must make a sample every whole number of plant steps (dt = {dt}), "
                                         f"got {every:.6g} steps per sample")
    for i, f in enumerate(sc.faults):
        if isinstance(f, MeasurementDropoutFault):
            if n is None:
                _fail(f"faults[{i}].kind", "measurement_dropout needs a [sensors] table")
            if fault_step(f.t, dt) < 1:
                _fail(f"faults[{i}].t", f"a measurement dropout starts after step 0 (t >= {dt / 2:g} s): "
                                        f"a vessel starts from a measurement, got {f.t}")
