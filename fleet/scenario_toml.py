"""A scenario's text form, TOML: read (decoded by msgspec into the typed `Scenario`, then every rule
checked by `fleet.validation`) and written back (`scenario_toml`, what a run records and serves when
the command line changed a field), so that what a run records reads back equal to what it ran.

`load_scenario(path)` returns a `Scenario` and its text or raises `ScenarioError` whose message names
the file, the field and the rule.
"""

from __future__ import annotations

import os
import re
import sys
import tomllib
from pathlib import Path as FsPath

import msgspec

from fleet import plugins, schema
from fleet.files import open_regular
from fleet.scenario import Scenario, ScenarioError
from fleet.validation import validate

MAX_SCENARIO_BYTES = 16 << 20  # a thousand ships with faults take well under 1 MiB


MAX_ERROR_CHARS = 300  # an error line quotes at most this much of what the file said


def clip(text: str, most: int = MAX_ERROR_CHARS) -> str:
    """`text` cut to `most` characters, its start and its end (where msgspec names the field),
    saying how much was left out: an error line never echoes a megabyte string back whole."""
    if len(text) <= most:
        return text
    half = most // 2
    return f"{text[:half]}...({len(text) - 2 * half:,} characters)...{text[-half:]}"


_AT = re.compile(r" - at `(\$[^`]*)`$")
_FIELD = re.compile(r"^(\$[^:\s]*): ")


def explain(message: str, raw: object) -> tuple[str, list[schema.PathPart]]:
    """msgspec's message made to say what would have been right, and the field path it is about:
    an unknown field gets the nearest name, an unknown value (an enum, a kind) the valid ones and
    the nearest."""
    at = _AT.search(message)
    own = _FIELD.match(message)  # fleet.validation's `$.gains.sigma: ...`
    if at is None and own is not None:
        return message, schema.parse_path(own.group(1))
    parts = schema.parse_path(at.group(1)) if at else []  # msgspec leaves out ` - at `$`` at the top
    unknown = re.match(r"Object contains unknown field `([^`]*)`", message)
    if unknown:
        name = unknown.group(1)
        names = schema.fields_at(Scenario, parts, raw)
        near = schema.nearest(name, names)
        hint = f"; did you mean `{near}`?" if near else (f" (fields here: {', '.join(names)})" if names else "")
        return message + hint, [*parts, name]
    value = re.match(r"Invalid (?:enum )?value (?:'([^']*)'|(\S+))", message)
    if value:
        valid = schema.choices(Scenario, parts, raw)
        if valid:
            near = schema.nearest(value.group(1) or value.group(2) or "", valid)
            guess = f"; did you mean {near!r}?" if near else ""
            return f"{message}; valid: {', '.join(valid)}{guess}", parts
    return message, parts


def _where(source: str, text: str, parts: list[schema.PathPart]) -> str:
    line = schema.line_of(text, parts) if parts else None
    return f"{source}:{line}" if line else source


def parse_scenario(text: str, source: str = "<scenario>") -> Scenario:
    """Decode and validate a scenario's TOML text. An error is one line: the source and the line of
    the field (`paper.toml:27: $.gains.sigma: must be in (0, 1], got 1.5`)."""
    try:
        raw = tomllib.loads(text)  # syntax errors with their line and column
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source}: TOML syntax error: {clip(str(exc))}") from None
    except RecursionError:
        raise ScenarioError(f"{source}: arrays or tables nested too deep for a scenario") from None
    try:
        sc = msgspec.toml.decode(text, type=Scenario)
    except msgspec.ValidationError as exc:
        message, parts = explain(clip(str(exc)), raw)
        raise ScenarioError(f"{_where(source, text, parts)}: {clip(message)}") from None
    except (msgspec.DecodeError, RecursionError):
        raise ScenarioError(f"{source}: arrays or tables nested too deep for a scenario") from None
    try:
        return validate(sc)
    except ScenarioError as exc:
        message, parts = explain(clip(str(exc)), raw)
        raise ScenarioError(f"{_where(source, text, parts)}: {clip(message)}") from None


def _toml_string(v: str) -> str:
    """A TOML basic string: any Unicode as is, quote and backslash escaped, control characters as
    \\uXXXX (JSON's \\ud83d-style surrogate pairs are not TOML)."""
    out = []
    for ch in v:
        if ch in ('"', "\\"):
            out.append("\\" + ch)
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return _toml_string(v)
    return "[" + ", ".join(_toml_value(x) for x in v) + "]"  # type: ignore[union-attr]


def _table(name: str, value: dict, tables: list[str]) -> None:
    """`[name]` with its values, then its sub-tables as `[name.sub]` (`[sea.current]`)."""
    def sub(v: object) -> bool:  # a sub-table, or an array of them
        return isinstance(v, dict) or (isinstance(v, list) and bool(v) and isinstance(v[0], dict))

    tables.append(f"\n[{name}]")
    tables += [f"{k} = {_toml_value(v)}" for k, v in value.items() if v is not None and not sub(v)]
    for k, v in value.items():
        if isinstance(v, dict):
            _table(f"{name}.{k}", v, tables)
        elif sub(v):
            for item in v:
                tables.append(f"\n[[{name}.{k}]]")
                tables += [f"{ik} = {_toml_value(iv)}" for ik, iv in item.items() if iv is not None]


def scenario_toml(sc: Scenario, header: str = "") -> str:
    """The scenario as TOML that `parse_scenario` reads back to an equal scenario (a test checks this
    for every shipped file): what a run records and serves when the command line changed a field."""
    tree = msgspec.to_builtins(sc)
    out = ["# " + "".join(ch if ch.isprintable() else "?" for ch in line) for line in header.splitlines()]
    tables: list[str] = []
    for key, value in tree.items():
        if isinstance(value, dict):
            _table(key, value, tables)
        elif isinstance(value, list) and value and isinstance(value[0], dict):
            for item in value:
                tables.append(f"\n[[{key}]]")
                tables += [f"{k} = {_toml_value(v)}" for k, v in item.items() if v is not None
                           and not isinstance(v, dict)]
                for k, v in item.items():  # a table of the item's own, e.g. [ships.gains]
                    if isinstance(v, dict):
                        tables.append(f"[{key}.{k}]")
                        tables += [f"{kk} = {_toml_value(vv)}" for kk, vv in v.items() if vv is not None]
        elif value is not None and value != []:
            out.append(f"{key} = {_toml_value(value)}")
    return "\n".join(out + tables) + "\n"


def with_overrides(sc: Scenario, source: str, **timing: object) -> tuple[Scenario, str]:
    """The scenario with [timing] fields set on the command line (None: keep), re-validated, and its
    TOML text (what the run records and serves to the vessels)."""
    given = {k: v for k, v in timing.items() if v is not None}
    flags = " ".join(f"--{k} {v}" for k, v in given.items())
    try:
        new = msgspec.structs.replace(sc, timing=msgspec.structs.replace(sc.timing, **given))
        validate(msgspec.convert(msgspec.to_builtins(new), Scenario))  # the types' own rules too
    except (ScenarioError, msgspec.ValidationError) as exc:
        raise ScenarioError(f"{source} with {flags}: {exc}") from None
    text = scenario_toml(new, f"{source}, with {flags} set on the command line")
    if parse_scenario(text, source) != new:  # what the run records must be what it runs
        raise RuntimeError(f"internal error: the TOML of {source} with {flags} does not read back equal")
    return new, text


def load_scenario(path: str | FsPath) -> tuple[Scenario, str]:
    """Read, decode and validate a scenario file; returns the scenario and its text."""
    p = FsPath(path)
    try:
        with open_regular(p) as f:
            raw = f.read(MAX_SCENARIO_BYTES + 1)
    except OSError as exc:
        raise ScenarioError(f"{p}: cannot read scenario file: {exc.strerror or exc}") from None
    if len(raw) > MAX_SCENARIO_BYTES:
        raise ScenarioError(f"{p}: a scenario file is at most {MAX_SCENARIO_BYTES >> 20} MiB")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[:exc.start].count(b"\n") + 1
        raise ScenarioError(f"{p}: not UTF-8 text (byte 0x{raw[exc.start]:02x} at line {line}); "
                            "TOML files are UTF-8") from None
    sc = parse_scenario(text, str(p))
    if any(plugins.is_plugin(s.controller) for s in sc.ships):
        sc, text = _with_plugins_resolved(sc, text, p)
    return sc, text


def _with_plugins_resolved(sc: Scenario, text: str, p: FsPath) -> tuple[Scenario, str]:
    """A scenario with plug-in controllers, made runnable anywhere: each `file.py` made absolute
    against the scenario file's directory (its nodes get the text alone), and each plug-in checked
    to load (the file is there, the module imports, the factory is callable), one line if not."""
    ships = []
    for i, s in enumerate(sc.ships):
        if plugins.is_plugin(s.controller):
            spec = plugins.resolved(s.controller, p.resolve().parent)
            try:
                plugins.load_factory(s.id, spec)
            except plugins.PluginError as exc:
                parts = schema.parse_path(f"$.ships[{i}].controller")
                raise ScenarioError(f"{_where(str(p), text, parts)}: $.ships[{i}].controller: {exc}") from None
            s = msgspec.structs.replace(s, controller=spec)
        ships.append(s)
    new = msgspec.structs.replace(sc, ships=ships)
    if new == sc:
        return sc, text
    new_text = scenario_toml(new, f"{p}, with its plug-in controllers' files made absolute")
    if parse_scenario(new_text, str(p)) != new:
        raise RuntimeError(f"internal error: the TOML of {p} with its plug-ins resolved does not read back equal")
    return new, new_text


def scenarios_dir() -> FsPath:
    """Where the shipped scenarios are: the source tree's `scenarios/` (a clone, an editable install),
    else the copy a wheel installs under the environment's `share/fleetsim/scenarios`."""
    here = FsPath(__file__).resolve().parent.parent / "scenarios"
    if here.is_dir():
        return here
    for prefix in (sys.prefix, sys.base_prefix):
        installed = FsPath(prefix) / "share" / "fleetsim" / "scenarios"
        if installed.is_dir():
            return installed
    return here


def default_scenario_path() -> FsPath:
    return scenarios_dir() / "paper.toml"


def shipped_scenarios() -> list[FsPath]:
    """Every shipped scenario file, by name."""
    return sorted(scenarios_dir().glob("*.toml"))


def find_scenario(arg: str, subdir: str = "") -> FsPath:
    """A scenario named on the command line: a file that exists, else a shipped one by its name
    (`paper`, `paper.toml`: scenarios/paper.toml; `subdir` "sweeps" for the shipped studies).
    A name that is neither is returned as given, for its reader to say it cannot be read."""
    p = FsPath(arg)
    if os.path.exists(p) or p.parent != FsPath("."):  # os.path: False, not an error, where one may not look
        return p
    shipped = scenarios_dir() / subdir / (arg if arg.endswith(".toml") else f"{arg}.toml")
    return shipped if shipped.is_file() else p


def scenario_not_found(arg: str, subdir: str = "") -> str:
    """The error for a scenario name that is no file and no shipped scenario: the nearest shipped names."""
    names = [f.stem for f in sorted((scenarios_dir() / subdir).glob("*.toml"))]
    near = schema.nearest(FsPath(arg).stem, names)
    guess = f"did you mean `{near}`? " if near else ""
    return f"{arg}: no such file, nor a shipped scenario of that name ({guess}`fleet scenarios` lists them)"
