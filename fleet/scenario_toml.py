"""A scenario's text form, TOML: read (decoded by msgspec into the typed `Scenario`, then every rule
checked by `fleet.validation`) and written back (`scenario_toml`, what a run records and serves when
the command line changed a field), so that what a run records reads back equal to what it ran.

`load_scenario(path)` returns a `Scenario` and its text or raises `ScenarioError` whose message names
the file, the field and the rule.
"""

from __future__ import annotations

import tomllib
from pathlib import Path as FsPath

import msgspec

from fleet.scenario import Scenario, ScenarioError
from fleet.validation import validate

MAX_SCENARIO_BYTES = 16 << 20  # a thousand ships with faults take well under 1 MiB


def parse_scenario(text: str, source: str = "<scenario>") -> Scenario:
    try:
        tomllib.loads(text)  # syntax errors with their line and column
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source}: TOML syntax error: {exc}") from None
    try:
        sc = msgspec.toml.decode(text, type=Scenario)
    except msgspec.ValidationError as exc:
        raise ScenarioError(f"{source}: {exc}") from None
    try:
        return validate(sc)
    except ScenarioError as exc:
        raise ScenarioError(f"{source}: {exc}") from None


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
                tables += [f"{k} = {_toml_value(v)}" for k, v in item.items() if v is not None]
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
        with p.open("rb") as f:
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
    return parse_scenario(text, str(p)), text


def default_scenario_path() -> FsPath:
    return FsPath(__file__).resolve().parent.parent / "scenarios" / "paper.toml"
