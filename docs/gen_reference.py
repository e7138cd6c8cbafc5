"""Write docs/scenario-reference.md, every scenario field and every fault kind, from the msgspec schema
(fleet/scenario.py, fleet/faults.py: each field's type and default, and its `fleet.spec.Doc`: meaning,
unit, rule, example), the README's table of shipped scenarios from their files, and docs/cli.md's
list of every option of every `fleet` command from its argparse parser (launch/cli.py).

    .venv/bin/python docs/gen_reference.py          # rewrite them
    .venv/bin/python docs/gen_reference.py --check  # exit 1 if one is out of date (a test runs this)
"""

from __future__ import annotations

import argparse
import sys
import typing
from pathlib import Path
from typing import Literal

import msgspec

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from fleet import schema  # noqa: E402
from fleet.faults import FaultSpec  # noqa: E402
from fleet.scenario import (  # noqa: E402
    CommsSpec,
    DisturbanceSpec,
    FormationSpec,
    GainSpec,
    LeaderSpec,
    PathSpec,
    RecordingSpec,
    Scenario,
    ShipSpec,
    TimingSpec,
)
from fleet.scenario_toml import _toml_value, load_scenario, shipped_scenarios  # noqa: E402
from fleet.spec import Doc, Range, field_docs  # noqa: E402

REFERENCE = ROOT / "docs" / "scenario-reference.md"
README = ROOT / "README.md"
BEGIN, END = "<!-- shipped scenarios: docs/gen_reference.py -->", "<!-- end of shipped scenarios -->"
CLI = ROOT / "docs" / "cli.md"
CLI_BEGIN, CLI_END = "<!-- every option: docs/gen_reference.py -->", "<!-- end of every option -->"

TABLES: list[tuple[str, type]] = [("[leader]", LeaderSpec), ("[[ships]]", ShipSpec), ("[gains]", GainSpec),
                                  ("[disturbance]", DisturbanceSpec), ("[timing]", TimingSpec),
                                  ("[formation]", FormationSpec), ("[comms]", CommsSpec),
                                  ("[recording]", RecordingSpec)]
_NAMES = {float: "number", int: "integer", str: "string", bool: "boolean"}


def type_name(tp: object) -> str:
    bare = typing.get_args(tp)[0] if typing.get_origin(tp) is typing.Annotated else tp
    optional = type(None) in typing.get_args(bare)
    tp = schema.strip(tp)
    vs = schema.variants(tp)
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if vs:
        name = "table, by `kind`"
    elif origin is Literal:
        name = " \\| ".join(f'`"{a}"`' for a in args)
    elif origin is tuple and args and typing.get_origin(args[0]) is tuple:
        name = f"{len(args)}x{len(typing.get_args(args[0]))} matrix"
    elif origin is tuple:
        name = "[" + ", ".join(type_name(a) for a in args) + "]"
    elif origin is list:
        inner = args[0]
        if schema.variants(inner):
            name = "array of tables, by `kind`"
        elif isinstance(inner, type) and issubclass(inner, msgspec.Struct):
            name = "array of tables"
        else:
            name = f"list of {type_name(inner)}"
    elif isinstance(tp, type) and issubclass(tp, msgspec.Struct):
        name = "table"
    else:
        name = _NAMES.get(tp, str(tp))  # type: ignore[call-overload]
    return name + (" or left out" if optional else "")


def _meta_rule(tp: object) -> str:
    """A rule msgspec itself checks (msgspec.Meta in the annotation, e.g. `Pos`)."""
    out = []
    stack = [tp]
    while stack:
        t = stack.pop()
        if typing.get_origin(t) is typing.Annotated:
            out += [m for m in t.__metadata__ if isinstance(m, msgspec.Meta)]
            stack.append(typing.get_args(t)[0])
    return "; ".join(Range(low=m.gt).text for m in out if m.gt is not None)


def _is_table(tp: object) -> bool:
    tp = schema.strip(tp)
    if typing.get_origin(tp) is list:
        tp = typing.get_args(tp)[0]
    return bool(schema.variants(tp)) or (isinstance(tp, type) and issubclass(tp, msgspec.Struct))


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _value(v: object) -> str:
    return f"`{_toml_value(v)}`"


def field_rows(cls: type) -> list[str]:
    defaults = {f.name: f for f in msgspec.structs.fields(cls)}
    rows = ["| field | type | unit | default | rule | example | meaning |", "|---|---|---|---|---|---|---|"]
    tag = schema.tag_of(cls)
    if tag:
        rows.append(f'| `{tag[0]}` | string | | required | `"{tag[1]}"` | `"{tag[1]}"` | this kind |')
    for name, (tp, doc) in field_docs(cls).items():
        doc = doc or Doc("")
        f = defaults[name]
        table = _is_table(tp)
        if f.default is not msgspec.NODEFAULT:
            default = "see below" if table else ("left out" if f.default is None else _value(f.default))
        elif f.default_factory is not msgspec.NODEFAULT:
            default = "none" if f.default_factory() == [] else "see below"
        else:
            default = "required"
        rules = [r for r in (_meta_rule(tp), doc.rule.text if doc.rule else "", doc.also) if r]
        example = doc.example if doc.example is not None else (
            None if f.default is msgspec.NODEFAULT or f.default is None or table else f.default)
        ex = "" if table else (_value(example) if example is not None else "")
        rows.append(f"| `{name}` | {type_name(tp)} | {doc.unit} | {default} | {_cell('; '.join(rules))} | "
                    f"{_cell(ex)} | {_cell(doc.text)} |")
    return rows


def example_block(cls: type, header: str) -> list[str]:
    """The kind as a TOML table, every field at its example (or default, if it has no example)."""
    lines = ["```toml", header]
    tag = schema.tag_of(cls)
    if tag:
        lines.append(f'{tag[0]} = "{tag[1]}"')
    defaults = {f.name: f for f in msgspec.structs.fields(cls)}
    for name, (_, doc) in field_docs(cls).items():
        v = doc.example if doc is not None and doc.example is not None else defaults[name].default
        if v is not msgspec.NODEFAULT and v is not None:
            lines.append(f"{name} = {_toml_value(v)}")
    return [*lines, "```"]


def _doc_of(cls: type) -> str:
    return " ".join((cls.__doc__ or "").split())


def reference() -> str:
    out = [
        "# Scenario reference",
        "",
        "<!-- generated by docs/gen_reference.py from fleet/scenario.py and fleet/faults.py: do not edit -->",
        "",
        "Every field of a scenario file and every fault kind, as the code reads them: this page is generated "
        "from the schema (each field's type, default and annotation: meaning, unit, rule, example), and a "
        "test fails when it is out of date. Units are SI; angles are in radians unless the name ends in "
        "`_deg`; positions are NED, x north and y east; times are simulation time. A rule is checked when "
        "the file is loaded, and a file that breaks one is refused with one line naming the file, the line, "
        "the field and the rule (exit code 4); nothing is started. `scenarios/paper.toml` is the case "
        "study, commented.",
        "",
        "## Top level",
        "",
        *field_rows(Scenario),
        "",
        "## `[path]`",
        "",
        "One of these kinds, chosen by `kind`.",
    ]
    for cls in schema.variants(PathSpec) or []:
        out += ["", f"### `kind = \"{schema.tag_of(cls)[1]}\"`", "", _doc_of(cls), "", *field_rows(cls), "",  # type: ignore[index]
                *example_block(cls, "[path]")]
    for header, cls in TABLES:
        out += ["", f"## `{header}`", "", _doc_of(cls), "", *field_rows(cls)]
    out += ["", "## `[[faults]]`", "",
            "Any number of faults, each a `[[faults]]` table chosen by `kind`. A fault acts at its time `t` in "
            "simulation time, in both timing modes, and is recorded as an event. The kinds marked *path "
            "following* act on the leader's links, which exist only under `[formation] strategy = "
            "\"path_following\"`."]
    for cls in schema.variants(FaultSpec) or []:
        out += ["", f"### `{schema.tag_of(cls)[1]}`", "", _doc_of(cls), "", *field_rows(cls), "",  # type: ignore[index]
                *example_block(cls, "[[faults]]")]
    return "\n".join(out) + "\n"


def scenario_table() -> str:
    rows = ["| scenario | ships | what it shows |", "|---|---|---|"]
    for f in shipped_scenarios():
        sc, _ = load_scenario(f)
        rows.append(f"| [`{f.stem}`](scenarios/{f.name}) | {len(sc.ships)} | {_cell(sc.description)} |")
    return "\n".join(rows)


def between_markers(text: str, begin: str, end: str, body: str, name: str) -> str:
    """`text` with what stands between its markers `begin` and `end` replaced by `body`."""
    if begin not in text or end not in text:
        raise SystemExit(f"{name} has no {begin} ... {end} markers")
    head, rest = text.split(begin, 1)
    _, tail = rest.split(end, 1)
    return f"{head}{begin}\n{body}\n{end}{tail}"


def readme_with_table(readme: str) -> str:
    return between_markers(readme, BEGIN, END, scenario_table(), "README.md")


def commands() -> list[tuple[str, str, argparse.ArgumentParser]]:
    """Every `fleet` subcommand, its one-line help and its parser, in the order `fleet --help` lists them."""
    from launch.cli import build_parser

    (sub,) = [a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)]
    helps = {c.dest: c.help or "" for c in sub._choices_actions}
    return [(name, helps.get(name, ""), parser) for name, parser in sub.choices.items()]


def visible_options(parser: argparse.ArgumentParser) -> list[argparse.Action]:
    """A parser's arguments as `--help` shows them (not -h itself, nor those it hides)."""
    return [a for a in parser._actions if not isinstance(a, argparse._HelpAction) and a.help != argparse.SUPPRESS]


def _takes(a: argparse.Action) -> str:
    if a.nargs == 0:
        return ""
    if a.choices:
        return "|".join(map(str, a.choices))
    return a.metavar or a.dest.upper()


def cli_options() -> str:
    """One table per command: each argument as written, what it takes, and its help (which gives the
    default)."""
    out = []
    for name, what, parser in commands():
        out += [f"### fleet {name}", "", f"{what[:1].upper()}{what[1:]}.", ""]
        rows = visible_options(parser)
        if not rows:
            out += ["No options.", ""]
            continue
        out += ["| argument | takes | meaning |", "|---|---|---|"]
        for a in rows:
            flag = ", ".join(f"`{o}`" for o in a.option_strings) or f"`{a.metavar or a.dest.upper()}`"
            takes = _takes(a) if a.option_strings else ("optional" if a.nargs == "?" else "")
            meaning = _cell(a.help or "").replace("<", "&lt;").replace(">", "&gt;")  # <run> is no HTML tag
            out.append(f"| {flag} | {_cell(f'`{takes}`' if takes else '')} | {meaning} |")
        out.append("")
    return "\n".join(out).strip("\n")


def cli_with_options(page: str) -> str:
    return between_markers(page, CLI_BEGIN, CLI_END, cli_options(), "docs/cli.md")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--check", action="store_true", help="exit 1 if a generated file is out of date, write nothing")
    a = ap.parse_args()
    want = {REFERENCE: reference(), README: readme_with_table(README.read_text()),
            CLI: cli_with_options(CLI.read_text())}
    stale = [p for p, text in want.items() if not p.exists() or p.read_text() != text]
    if a.check:
        for p in stale:
            print(f"{p.relative_to(ROOT)} is out of date: run `python docs/gen_reference.py`", file=sys.stderr)
        return 1 if stale else 0
    for p in stale:
        p.write_text(want[p])
        print(f"wrote {p.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
