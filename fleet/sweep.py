"""Sweep files: a base scenario and what varies over a study of many runs (grid x seeded draws).

Pure: the file's schema and rules, the field paths into a scenario, the seeded draws, the drawn
scenarios (each through the scenario file's own validation), the result row of one run and the
summary of many. `launch/sweep.py` is the process shell that runs them on Dask.

A field path names a scenario field as the TOML spells it: `gains.gamma`, `ships[0].eta0`,
`ships[*].eta0` (every ship), `gains.K_nu[1][1]`. Runs are the full factorial of the [[grid]] axes
times `samples` draws; the draw of sample s comes from a numpy Generator seeded with (seed, s)
alone, so a run's scenario depends on neither the order runs finish in nor the grid point (every
grid point sees the same draws: common random numbers). A draw is uniform in [low, high] or one of
`choices`; a [[derived]] field follows another of the same run (a restart 30 s after a drawn kill).
A sweep that sets a field of `faults` is a fault study: its rows add `fault_study`'s columns.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn

import msgspec
import numpy as np

from fleet.files import open_regular
from fleet.metrics import FAULT_STUDY_FIELDS, fault_study, formation_error, run_leader, settled_stats, ship_summary
from fleet.scenario import Scenario, ScenarioError
from fleet.scenario_toml import load_scenario, parse_scenario, scenario_toml
from fleet.validation import name_problem, validate

STATUSES = ("ok", "not_settled", "diverged", "failed")
MAX_RUNS = 1_000_000
_SEGMENT = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)((?:\[(?:\d+|\*)\])*)$")
_INDEX = re.compile(r"\[(\d+|\*)\]")


class SweepError(ScenarioError):
    """A sweep file broke a rule; the message names the field and the rule."""


class _Base(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    pass


class GridAxis(_Base):
    """One axis of the full factorial: every value is set at every named field."""

    field: str | list[str]
    values: list[Any]
    name: str | None = None  # the column's name in results.csv (default: the field)


class RandomAxis(_Base):
    """Drawn per sample: uniform per component in [low, high], or one of `choices` (each equally
    likely; any values the field takes: ship ids, kinds, vectors)."""

    field: str
    low: float | list[float] | None = None
    high: float | list[float] | None = None
    choices: list[Any] | None = None


class DerivedField(_Base):
    """Set from another field of the same run after the grid and the draws: the value at `from`,
    plus `offset` if given (a restart 30 s after a drawn kill: field = "faults[1].t",
    from = "faults[0].t", offset = 30.0). In file order, so one may read an earlier one."""

    field: str
    source: str = msgspec.field(name="from")
    offset: float | None = None


class SweepSpec(_Base):
    name: str
    base: str  # the base scenario, relative to the sweep file
    samples: int = 1
    seed: int = 0
    duration: float | None = None  # overrides the base's timing.duration
    description: str = ""
    grid: list[GridAxis] = []
    random: list[RandomAxis] = []
    derived: list[DerivedField] = []


Key = str | int
Where = tuple[Key, ...]


@dataclass(frozen=True)
class SweepRun:
    run_id: int
    grid_index: int
    sample: int
    values: dict[str, object]  # column -> the value it was given (grid values as given, draws as floats)
    scenario: Scenario
    text: str  # the drawn scenario's TOML: what the run records and `fleet run` reads back equal


@dataclass(frozen=True)
class Sweep:
    spec: SweepSpec
    source: str
    text: str
    base_path: Path
    base: Scenario
    runs: list[SweepRun]
    grid_columns: list[str]
    random_columns: list[str]
    derived_columns: list[str]
    varies_faults: bool  # a fault study: a grid axis, a draw or a derived field sets a field of `faults`

    @property
    def columns(self) -> list[str]:
        return self.grid_columns + self.random_columns + self.derived_columns

    def fingerprint(self) -> str:
        """A digest of every run's scenario: a resumed sweep must be the same study. Only the fields
        that differ from their defaults count, so a release that adds a field (its default keeps the
        old behaviour) can still finish a study an earlier one began."""
        h = hashlib.sha256()
        for r in self.runs:
            h.update(f"{r.run_id}\n".encode())
            h.update(msgspec.json.encode(non_default_fields(r.scenario)))
        return h.hexdigest()


def non_default_fields(value: object) -> object:
    """A struct as builtins without the fields that hold their default, recursively."""
    if isinstance(value, msgspec.Struct):
        out = {}
        for f in msgspec.structs.fields(value):
            v = getattr(value, f.name)
            default = f.default if f.default is not msgspec.NODEFAULT else (
                f.default_factory() if f.default_factory is not msgspec.NODEFAULT else msgspec.NODEFAULT)
            if default is msgspec.NODEFAULT or v != default:
                out[f.encode_name] = non_default_fields(v)
        tag = value.__struct_config__.tag
        return {"_tag": tag, **out} if tag is not None else out
    if isinstance(value, list | tuple):
        return [non_default_fields(v) for v in value]
    if isinstance(value, dict):
        return {k: non_default_fields(v) for k, v in value.items()}
    return msgspec.to_builtins(value)


def _fail(field: str, rule: str) -> NoReturn:
    raise SweepError(f"$.{field}: {rule}")


def _show(where: Where) -> str:
    out = ""
    for k in where:
        out += f"[{k}]" if isinstance(k, int) else (f".{k}" if out else k)
    return out


def parse_field(path: str) -> list[Key]:
    """`ships[*].eta0` -> ['ships', '*', 'eta0']; indices as ints. Raises ValueError on bad syntax."""
    if not path:
        raise ValueError("empty field path")
    out: list[Key] = []
    for seg in path.split("."):
        mt = _SEGMENT.match(seg)
        if not mt:
            raise ValueError(f"bad field path {path!r} (fields joined by '.', indices as [N] or [*])")
        out.append(mt.group(1))
        out += [i if i == "*" else int(i) for i in _INDEX.findall(mt.group(2))]
    return out


def resolve(tree: dict, path: str) -> list[Where]:
    """Every concrete place a field path names in the scenario's tree (a `*` expands to each index).
    Raises ValueError naming the first part of the path that does not exist."""
    keys = parse_field(path)
    places: list[Where] = [()]
    for k in keys:
        nxt: list[Where] = []
        for where in places:
            node = _get(tree, where)
            if k == "*" or isinstance(k, int):
                if not isinstance(node, list):
                    raise ValueError(f"{path!r}: {_show(where)} is not a list")
                if k == "*":
                    if not node:
                        raise ValueError(f"{path!r}: {_show(where)} is empty")
                    nxt += [(*where, i) for i in range(len(node))]
                elif k >= len(node):
                    raise ValueError(f"{path!r}: {_show(where)} has {len(node)} entries, no index {k}")
                else:
                    nxt.append((*where, k))
            else:
                if not isinstance(node, dict):
                    raise ValueError(f"{path!r}: {_show(where)} has no fields (it is a value)")
                if k not in node:
                    known = ", ".join(sorted(node))
                    at = f"in {_show(where)} " if where else ""
                    raise ValueError(f"{path!r}: no field `{k}` {at}(fields: {known})")
                nxt.append((*where, k))
        places = nxt
    return places


def _resolve_at(tree: dict, path: str, field: str) -> list[Where]:
    """`resolve`, or a SweepError naming the sweep file's `field` that holds the path."""
    try:
        return resolve(tree, path)
    except ValueError as exc:
        _fail(field, str(exc))


def _get(tree: object, where: Where) -> Any:
    node: Any = tree
    for k in where:
        node = node[k]
    return node


def _set(tree: object, where: Where, value: object) -> None:
    _get(tree, where[:-1])[where[-1]] = copy.deepcopy(value)


def _number(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _check_draw(i: int, ax: RandomAxis, leaves: list[object]) -> int:
    """The number of components of the axis's draw (0: a number; -1: one of its choices); raises
    naming the rule it breaks."""
    where = f"random[{i}]"
    if ax.choices is not None:
        if ax.low is not None or ax.high is not None:
            _fail(f"{where}.choices", "give either `choices` or `low` and `high`, not both")
        if not ax.choices:
            _fail(f"{where}.choices", "must hold at least one value")
        return -1
    if ax.low is None or ax.high is None:
        _fail(f"{where}.{'low' if ax.low is None else 'high'}", "missing: give `low` and `high`, or `choices`")
    lo, hi = ax.low, ax.high
    lo_v = [lo] if _number(lo) else lo
    hi_v = [hi] if _number(hi) else hi
    if _number(lo) != _number(hi) or len(lo_v) != len(hi_v):  # type: ignore[arg-type]
        _fail(f"{where}.high", f"must have the shape of low ({lo!r}), got {hi!r}")
    for j, (a, b) in enumerate(zip(lo_v, hi_v, strict=True)):  # type: ignore[arg-type]
        if not (math.isfinite(a) and math.isfinite(b)):
            _fail(f"{where}.low", f"low and high must be finite, got {a} and {b}")
        if a > b:
            _fail(f"{where}.low", f"must be <= high, component {j}: {a} > {b}")
    n = 0 if _number(lo) else len(lo_v)  # type: ignore[arg-type]
    for leaf in leaves:
        if leaf is None:
            continue  # an unset optional field: the drawn value sets it (validation judges it)
        shape = 0 if _number(leaf) else len(leaf) if isinstance(leaf, list) and all(map(_number, leaf)) else -1
        if shape != n:
            what = "a number" if shape == 0 else f"a list of {shape} numbers" if shape > 0 else "not numbers"
            _fail(f"{where}.low", f"{ax.field!r} is {what}; low and high must match it, got {lo!r}")
    return n


def decode_sweep(text: str, source: str) -> SweepSpec:
    try:
        tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SweepError(f"{source}: TOML syntax error: {exc}") from None
    try:
        return msgspec.toml.decode(text, type=SweepSpec)
    except msgspec.ValidationError as exc:
        raise SweepError(f"{source}: {exc}") from None


def build_sweep(spec: SweepSpec, text: str, source: str, base_dir: Path) -> Sweep:
    """Every run of the sweep, each scenario drawn and validated. Raises SweepError (or the base's
    ScenarioError) with one line naming the file, the field and the rule."""
    try:
        return _build(spec, text, source, base_dir)
    except SweepError as exc:
        raise SweepError(f"{source}: {exc}") from None


def _build(spec: SweepSpec, text: str, source: str, base_dir: Path) -> Sweep:
    problem = name_problem(spec.name)  # the run names' rule: the sweep's name is a folder and a key prefix
    if problem:
        _fail("name", problem)
    if spec.samples < 1:
        _fail("samples", f"must be >= 1, got {spec.samples}")
    if spec.samples > 1 and not spec.random:
        _fail("samples", f"{spec.samples} samples with no [[random]] axis would repeat one run")
    if spec.seed < 0:
        _fail("seed", f"must be >= 0, got {spec.seed}")
    base_path = (base_dir / spec.base).resolve()
    try:
        base, _ = load_scenario(base_path)
    except ScenarioError as exc:
        raise SweepError(f"$.base: {exc}") from None
    tree = msgspec.json.decode(msgspec.json.encode(base))  # plain dicts and lists, every field
    if spec.duration is not None:
        tree["timing"]["duration"] = spec.duration
    grid_places: list[list[Where]] = []
    grid_columns: list[str] = []
    varied: list[Where] = []  # every place a grid axis, a draw or a derived field sets
    for i, ax in enumerate(spec.grid):
        fields = [ax.field] if isinstance(ax.field, str) else ax.field
        if not fields:
            _fail(f"grid[{i}].field", "names no field")
        places: list[Where] = []
        for f in fields:
            places += _resolve_at(tree, f, f"grid[{i}].field")
        if not ax.values:
            _fail(f"grid[{i}].values", "must hold at least one value")
        col = ax.name or "+".join(fields)
        if col in grid_columns:
            _fail(f"grid[{i}]", f"the column {col!r} is already another grid axis (give `name`)")
        grid_places.append(places)
        grid_columns.append(col)
        varied += places
    rand_places: list[list[Where]] = []
    rand_columns: list[str] = []
    for i, ax in enumerate(spec.random):
        places = _resolve_at(tree, ax.field, f"random[{i}].field")
        n = _check_draw(i, ax, [_get(tree, w) for w in places])
        rand_places.append(places)
        varied += places
        for w in places:
            rand_columns += [_show(w)] if n <= 0 else [f"{_show(w)}[{j}]" for j in range(n)]
    derived: list[tuple[list[Where], Where]] = []
    derived_columns: list[str] = []
    for i, dv in enumerate(spec.derived):
        places = _resolve_at(tree, dv.field, f"derived[{i}].field")
        src = _resolve_at(tree, dv.source, f"derived[{i}].from")
        if len(src) != 1:
            _fail(f"derived[{i}].from", f"{dv.source!r} names {len(src)} places; it must name one")
        if src[0] in places:
            _fail(f"derived[{i}].from", f"{dv.source!r} is the field it sets")
        if dv.offset is not None and not math.isfinite(dv.offset):
            _fail(f"derived[{i}].offset", f"must be finite, got {dv.offset}")
        derived.append((places, src[0]))
        varied += places
        derived_columns += [_show(w) for w in places]
    columns = grid_columns + rand_columns + derived_columns
    if len(set(columns)) != len(columns) or len(set(varied)) != len(varied):
        dup = sorted({c for c in columns if columns.count(c) > 1}
                     | {_show(w) for w in varied if varied.count(w) > 1})
        _fail("random" if spec.random else "derived", f"a field is varied twice: {', '.join(dup)}")
    n_grid = math.prod(len(ax.values) for ax in spec.grid)
    if n_grid * spec.samples > MAX_RUNS:
        _fail("samples", f"grid x samples = {n_grid * spec.samples:,} runs, more than {MAX_RUNS:,}")
    draws = [draw(spec, tree, rand_places, s) for s in range(spec.samples)]
    points = list(itertools.product(*(ax.values for ax in spec.grid)))

    def make(run_id: int, g: int, s: int, sample: list[tuple[Where, object]]) -> tuple[dict, dict[str, object]]:
        """The run's scenario tree and the values it was given, by column."""
        t = copy.deepcopy(tree)
        values: dict[str, object] = {}
        for col, places, v in zip(grid_columns, grid_places, points[g], strict=True):
            for w in places:
                _set(t, w, v)
            values[col] = v
        for w, v in sample:
            _set(t, w, v)
            if isinstance(v, list) and v and all(map(_number, v)) and not _is_choice(spec, w, rand_places):
                values.update({f"{_show(w)}[{j}]": x for j, x in enumerate(v)})
            else:
                values[_show(w)] = v
        for i, ((places, src), dv) in enumerate(zip(derived, spec.derived, strict=True)):
            v = _get(t, src)
            if dv.offset is not None:
                if not _number(v):
                    _fail(f"derived[{i}].offset", f"{dv.source!r} is {v!r} in run {run_id}, not a number to offset")
                v = v + dv.offset
            for w in places:
                _set(t, w, v)
                values[_show(w)] = v
        t["name"] = f"{spec.name}-{run_id}"
        return t, values

    t, values = make(0, 0, 0, draws[0])
    runs = [_drawn_scenario(source, spec, 0, 0, 0, values, t)]
    # every choice is a valid value in run 0, drawn or not (a typo among 3 may never be drawn in a few runs)
    for i, (ax, places) in enumerate(zip(spec.random, rand_places, strict=True)):
        for j, c in enumerate(ax.choices or ()):
            sample = [(w, c if w in places else v) for w, v in draws[0]]
            t, values = make(0, 0, 0, sample)
            try:
                validate(msgspec.convert(t, Scenario))
            except (ScenarioError, msgspec.ValidationError) as exc:
                _fail(f"random[{i}].choices[{j}]", f"{c!r} at {ax.field}: {exc}")
    for g in range(len(points)):
        for s in range(spec.samples):
            run_id = g * spec.samples + s
            if run_id == 0:
                continue
            t, values = make(run_id, g, s, draws[s])
            runs.append(_drawn_scenario(source, spec, run_id, g, s, values, t))
    return Sweep(spec, source, text, base_path, base, runs, grid_columns, rand_columns, derived_columns,
                 any(w and w[0] == "faults" for w in varied))


def _is_choice(spec: SweepSpec, where: Where, places: list[list[Where]]) -> bool:
    return any(ax.choices is not None and where in ps for ax, ps in zip(spec.random, places, strict=True))


def draw(spec: SweepSpec, tree: dict, places: list[list[Where]], sample: int) -> list[tuple[Where, object]]:
    """Sample `sample`'s draw: (place, value) for every place of every [[random]] axis, in file order,
    from a Generator seeded with (seed, sample) alone."""
    rng = np.random.default_rng([spec.seed, sample])
    out: list[tuple[Where, object]] = []
    for ax, ps in zip(spec.random, places, strict=True):
        for w in ps:
            if ax.choices is not None:
                out.append((w, copy.deepcopy(ax.choices[int(rng.integers(len(ax.choices)))])))
                continue
            v = np.asarray(rng.uniform(np.asarray(ax.low, dtype=float), np.asarray(ax.high, dtype=float)))
            out.append((w, [float(x) for x in v] if v.ndim else float(v)))
    return out


def _drawn_scenario(source: str, spec: SweepSpec, run_id: int, g: int, s: int, values: dict[str, object],
                    tree: dict) -> SweepRun:
    said = ", ".join(f"{k} = {v!r}" for k, v in values.items() if k in _first_columns(values))
    where = f"run {run_id}" + (f" ({said})" if said else "")
    try:
        sc = validate(msgspec.convert(tree, Scenario))
    except (ScenarioError, msgspec.ValidationError) as exc:
        raise SweepError(f"{where}: {exc}") from None
    text = scenario_toml(sc, f"run {run_id} of sweep {spec.name} ({source})")
    if parse_scenario(text, where) != sc:  # what the run records must be what it runs
        raise RuntimeError(f"internal error: the TOML of {where} does not read back equal")
    return SweepRun(run_id, g, s, values, sc, text)


def _first_columns(values: dict[str, object], most: int = 4) -> list[str]:
    return list(values)[:most]


MAX_SWEEP_BYTES = 16 << 20  # as a scenario file


def load_sweep(path: str | Path) -> Sweep:
    p = Path(path)
    try:
        with open_regular(p) as f:
            raw = f.read(MAX_SWEEP_BYTES + 1)
    except OSError as exc:
        raise SweepError(f"{p}: cannot read sweep file: {exc.strerror}") from None
    if len(raw) > MAX_SWEEP_BYTES:
        raise SweepError(f"{p}: a sweep file is at most {MAX_SWEEP_BYTES >> 20} MiB")
    try:
        text = raw.decode()
    except UnicodeDecodeError:
        raise SweepError(f"{p}: not UTF-8 text") from None
    return build_sweep(decode_sweep(text, str(p)), text, str(p), p.parent)


# -- one run's row, many runs' summary ---------------------------------------------------------------

SHIP_FIELDS = ("settle_s", "final_error_m", "max_error_m", "max_tau_X", "max_tau_Y", "max_tau_N")
SETTLED_FIELDS = ("settled_p95_m", "settled_mean_m")  # the worst ship's, over the settled window (fleet.metrics)


def row_columns(sweep: Sweep) -> list[str]:
    ships = [f"ship{sid}_{f}" for sid in sweep.base.ship_ids for f in SHIP_FIELDS]
    study = list(FAULT_STUDY_FIELDS) if sweep.varies_faults else []
    return ["run_id", *sweep.columns, "status", "settle_s", *SETTLED_FIELDS, *study, *ships, "wall_s", "error"]


def result_row(sc: Scenario, steps: np.ndarray, eta: dict[int, np.ndarray],
               thrust: dict[int, tuple[np.ndarray, np.ndarray]], events: list = (),  # type: ignore[assignment]
               broadcasts: list = ()) -> dict:  # type: ignore[assignment]
    """A finished run's numbers, as `fleet run`'s report computes them (fleet.metrics.ship_summary)
    against the run's leader (`run_leader`: the leader's `broadcasts` under path following): per
    ship the time it is within the slot tolerance for good, final and max formation error, max
    |tau| per axis as applied (after saturation); the run's settle time is its slowest ship's, its
    settled p95 and mean the worst ship's formation error statistics over the settled window (the
    last half of the run, `fleet.metrics.settled_stats`); and what its first fault did
    (`fault_study`; all None without faults).

    `eta`: ship -> (N, 3) states at `steps` (every ship at the same steps); `thrust`: ship ->
    (times, (M, 3) commands); `events`: the run's. From the in-process engine's arrays or from a
    recording (`logging_tools.report.recorded_row`), the same numbers."""
    steps = np.asarray(steps)
    t = steps * sc.timing.dt
    leader, U = run_leader(sc, list(broadcasts), int(steps.max()) + 1 if len(steps) else 1)
    row: dict[str, object] = {}
    settled, p95, mean = [], [], []
    for sid in sc.ship_ids:
        cmd_t, tau = thrust[sid]
        s = ship_summary(sc, sid, steps, t, eta[sid], cmd_t, tau, leader)
        mu, q = settled_stats(t, formation_error(sc, sid, steps, eta[sid], leader))
        mean.append(mu)
        p95.append(q)
        X, Y, N = (s["max_abs_tau"][a] for a in "XYN")
        row.update({f"ship{sid}_settle_s": s["time_to_slot_s"],
                    f"ship{sid}_final_error_m": s["final_formation_error_m"],
                    f"ship{sid}_max_error_m": s["max_formation_error_m"], f"ship{sid}_max_tau_X": X,
                    f"ship{sid}_max_tau_Y": Y, f"ship{sid}_max_tau_N": N})
        settled.append(s["time_to_slot_s"])
    ok = all(x is not None for x in settled)
    row["settle_s"] = max(settled) if ok else None  # type: ignore[type-var]
    row["status"] = "ok" if ok else "not_settled"
    row["settled_p95_m"] = None if None in p95 else max(p95)  # type: ignore[type-var]
    row["settled_mean_m"] = None if None in mean else max(mean)  # type: ignore[type-var]
    row.update(fault_study(sc, steps, eta, list(events), leader, U))
    return row


def cell_value(cell: object) -> object:
    """A results.csv cell as the value it holds: a number, a list (grid values), None, else the text."""
    if not isinstance(cell, str):
        return cell
    if cell == "":
        return None
    try:
        return msgspec.json.decode(cell)
    except msgspec.DecodeError:
        return cell


def _percentile(xs: list[float], q: float) -> float | None:
    return float(np.percentile(np.array(xs), q)) if xs else None


def summarize_rows(sweep: Sweep, rows: list[dict], wall_s: float, interrupted: bool) -> dict:
    """Counts by status, the settle-time distribution of the runs that settled, the runs that did not,
    and per grid point the same in short."""
    by_id = {int(r["run_id"]): r for r in rows}
    counts = {s: sum(1 for r in by_id.values() if r["status"] == s) for s in STATUSES}
    settle = [float(r["settle_s"]) for r in by_id.values() if r["status"] == "ok"]
    worst = max((r for r in by_id.values() if r["status"] == "ok"), key=lambda r: float(r["settle_s"]), default=None)
    out: dict[str, object] = {
        "sweep": sweep.spec.name, "file": sweep.source, "base": str(sweep.base_path), "runs": len(sweep.runs),
        "done": len(by_id), "missing": len(sweep.runs) - len(by_id), "interrupted": interrupted,
        "counts": counts, "wall_time_s": wall_s,
        "settle_s": {"min": min(settle, default=None), "p50": _percentile(settle, 50),
                     "p90": _percentile(settle, 90), "p99": _percentile(settle, 99), "max": max(settle, default=None),
                     "worst_run": None if worst is None else int(worst["run_id"])},
        "not_ok": [{"run_id": int(r["run_id"]), "status": r["status"], "error": r.get("error") or None,
                    **{c: cell_value(r.get(c)) for c in sweep.columns}}
                   for _, r in sorted(by_id.items()) if r["status"] != "ok"],
        "fingerprint": sweep.fingerprint(),
    }
    if sweep.spec.grid:
        points = []
        for g, point in enumerate(itertools.product(*(ax.values for ax in sweep.spec.grid))):
            mine = [r for r in by_id.values() if int(r["run_id"]) // sweep.spec.samples == g]
            ok = [r for r in mine if r["status"] == "ok"]
            tau = {ax: max((float(r[f"ship{sid}_max_tau_{ax}"]) for r in mine if r["status"] in ("ok", "not_settled")
                            for sid in sweep.base.ship_ids), default=None) for ax in "XYN"}
            points.append({**dict(zip(sweep.grid_columns, point, strict=True)), "runs": len(mine), "ok": len(ok),
                           "settle_max_s": max((float(r["settle_s"]) for r in ok), default=None),
                           "settle_p50_s": _percentile([float(r["settle_s"]) for r in ok], 50),
                           "settled_p95_p50_m": _percentile([float(r["settled_p95_m"]) for r in mine
                                                             if r.get("settled_p95_m") not in (None, "")], 50),
                           "max_abs_tau": tau})
        out["grid"] = points
    if sweep.varies_faults:
        out["fault_study"] = fault_study_summary(sweep, list(by_id.values()))
    return out


def _distribution(xs: list[float]) -> dict[str, float | None]:
    return {"min": min(xs, default=None), "p50": _percentile(xs, 50), "p90": _percentile(xs, 90),
            "max": max(xs, default=None)}


def grid_point_of(sweep: Sweep, row: dict) -> int:
    return int(row["run_id"]) // sweep.spec.samples


def fault_study_summary(sweep: Sweep, rows: list[dict]) -> list[dict]:
    """Per grid point (one entry without a grid) the distribution of each fault-study column over
    the runs that finished (ok or not settled), and how many had none (never noticed, never whole
    again)."""
    out = []
    for g, point in enumerate(itertools.product(*(ax.values for ax in sweep.spec.grid))):
        mine = [r for r in rows if grid_point_of(sweep, r) == g and r["status"] in ("ok", "not_settled")]
        entry: dict[str, object] = {**dict(zip(sweep.grid_columns, point, strict=True)), "runs": len(mine)}
        for f in FAULT_STUDY_FIELDS:
            vals = [cell_value(r.get(f)) for r in mine]
            xs = [float(v) for v in vals if v is not None]  # type: ignore[arg-type]
            entry[f] = {**_distribution(xs), "none": len(vals) - len(xs)}
        out.append(entry)
    return out
