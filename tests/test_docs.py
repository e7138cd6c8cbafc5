"""The documentation a newcomer meets: the README's two commands are the ones CI runs, its table of
shipped scenarios misses none, the scenario reference is the schema's (regenerated, it is the same
page; every field documented; every example in it loads), and the MkDocs site builds with --strict."""

import shutil
import subprocess
import sys
import tomllib

import msgspec
import pytest
from conftest import ROOT

from fleet import schema
from fleet.scenario import PathSpec, Scenario
from fleet.scenario_toml import parse_scenario
from fleet.spec import field_docs

README = (ROOT / "README.md").read_text()
REFERENCE = (ROOT / "docs" / "scenario-reference.md").read_text()
PAPER = (ROOT / "scenarios" / "paper.toml").read_text()
FAULT_KINDS = ["kill", "restart", "freeze", "command_loss", "command_delay", "thrust_limit", "disturbance",
               "recorder_kill", "leader_loss", "leader_delay", "feedback_loss", "feedback_delay", "measurement_dropout"]


def readme_commands() -> list[str]:
    block = README.split("```sh\n", 1)[1].split("```", 1)[0]
    return block.strip().splitlines()


def test_the_readme_has_its_two_commands_and_ci_ends_with_the_test_command():
    run, test = readme_commands()
    check = "python3 -c 'import sys; sys.exit(sys.version_info < (3, 11) and \"fleetsim needs Python 3.11 or newer\")'"
    setup = f"{check} && python3 -m venv .venv && .venv/bin/pip install -q -e '.[test]'"
    assert run == f"{setup} && .venv/bin/fleet run"
    assert test == f"{setup} && .venv/bin/python -m pytest -q"
    ci = (ROOT / ".ci" / "run").read_text().strip().splitlines()
    assert ci[-1] == test
    assert "set -euo pipefail" in ci  # a failing step fails CI
    (build,) = [line for line in ci if "mkdocs build" in line]
    assert "--strict" in build and ci.index(build) < len(ci) - 1


def test_the_readme_reads_in_five_minutes():
    assert len(README.split()) <= 1200  # about 250 words a minute


def test_the_readme_table_lists_every_shipped_scenario_with_its_description():
    table = README.split("<!-- shipped scenarios: docs/gen_reference.py -->")[1].split("<!-- end")[0]
    rows = [line for line in table.strip().splitlines()[2:]]
    shipped = sorted((ROOT / "scenarios").glob("*.toml"))
    assert len(rows) == len(shipped)
    for f, row in zip(shipped, rows, strict=True):
        doc = tomllib.loads(f.read_text())
        assert row == f"| [`{f.stem}`](scenarios/{f.name}) | {len(doc['ships'])} | {doc['description']} |"


def test_every_local_link_of_the_readme_exists():
    import re

    for target in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", README):
        if not target.startswith("http"):
            assert (ROOT / target).exists(), target


@pytest.mark.timeout(120)
def test_the_generated_pages_are_up_to_date():
    p = subprocess.run([sys.executable, str(ROOT / "docs" / "gen_reference.py"), "--check"], capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 0, p.stderr


def _is_struct(tp: object) -> bool:
    return isinstance(tp, type) and issubclass(tp, msgspec.Struct)


def _tables(tp: object) -> list[type]:
    """The Structs a field's type holds: itself, a list's items, a union's variants."""
    tp = schema.strip(tp)
    if schema.variants(tp):
        return schema.variants(tp)
    if _is_struct(tp):
        return [tp]
    return [c for arg in getattr(tp, "__args__", ()) for c in _tables(arg)]


def _specs(tp: object, seen: set) -> None:
    for cls in _tables(tp):
        if cls not in seen:
            seen.add(cls)
            for sub, _ in field_docs(cls).values():
                _specs(sub, seen)


def test_every_field_of_every_table_says_what_it_is_and_every_required_one_has_an_example():
    seen: set = set()
    _specs(Scenario, seen)
    assert len(seen) >= 10 + len(FAULT_KINDS)
    for cls in seen:
        assert (cls.__doc__ or "").strip() and "Create and return" not in cls.__doc__, cls
        defaults = {f.name: f for f in msgspec.structs.fields(cls)}
        for name, (tp, doc) in field_docs(cls).items():
            assert doc is not None and doc.text, f"{cls.__name__}.{name}"
            f = defaults[name]
            if f.required and not _tables(tp):  # a table is shown by its own section
                assert doc.example is not None, f"{cls.__name__}.{name}: a required field needs an example"


def test_the_reference_has_every_fault_kind_and_path_kind():
    for kind in FAULT_KINDS:
        assert f"\n### `{kind}`\n" in REFERENCE
    for kind in ("line", "sinusoid", "circle", "waypoints"):
        assert f'\n### `kind = "{kind}"`\n' in REFERENCE
    assert "delay_ms" in REFERENCE and "| `delay` |" not in REFERENCE


def _examples(section: str) -> list[str]:
    text = REFERENCE.split(section, 1)[1]
    return [b.split("```", 1)[0] for b in text.split("```toml\n")[1:]]


def test_every_fault_example_in_the_reference_loads():
    """Each kind's example, added to the case study (under path following, so that the leader's links
    exist), is a valid scenario: what the page shows can be copied."""
    blocks = _examples("## `[[faults]]`")
    assert len(blocks) == len(FAULT_KINDS)
    base = PAPER + '\n[formation]\nstrategy = "path_following"\n'
    for block in blocks:
        before = '[[faults]]\nkind = "kill"\nship = 1\nt = 10.0\n' if 'kind = "restart"' in block else ""
        if 'kind = "measurement_dropout"' in block:
            before = "\n[sensors]\nposition_sigma = 0.01\n"  # a dropout needs sensors to drop
        sc = parse_scenario(base + "\n" + before + block, "example")
        assert sc.faults[-1].t < sc.timing.duration


def test_every_path_example_in_the_reference_loads():
    blocks = _examples("## `[path]`")[:len(schema.variants(PathSpec))]
    head, tail = PAPER.split("[path]")[0], "[leader]" + PAPER.split("[leader]")[1]
    kinds = {type(parse_scenario(head + block + "\n" + tail, "example").path).__name__ for block in blocks}
    assert kinds == {"LinePath", "SinusoidPath", "CirclePath", "WaypointPath"}


@pytest.mark.timeout(300)
def test_the_documentation_site_builds_strictly(tmp_path):
    mkdocs = shutil.which("mkdocs", path=str(ROOT / ".venv" / "bin")) or shutil.which("mkdocs")
    if mkdocs is None:
        pytest.skip("mkdocs not installed: pip install -e '.[docs]' (CI does)")
    p = subprocess.run([mkdocs, "build", "--strict", "--site-dir", str(tmp_path / "site")], cwd=ROOT,
                       capture_output=True, text=True, timeout=300, env={"NO_MKDOCS_2_WARNING": "1",
                                                                         "PATH": "/usr/bin:/bin"})
    assert p.returncode == 0, p.stderr[-3000:]
    assert (tmp_path / "site" / "scenario-reference" / "index.html").exists()


def test_the_commands_page_names_every_command():
    import argparse

    from launch.cli import build_parser

    (sub,) = [a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)]
    block = (ROOT / "docs" / "cli.md").read_text().split("```\n", 1)[1].split("```", 1)[0]
    named = {w for line in block.splitlines() if line.startswith("fleet ") for w in line.split()[1].split("|")}
    assert named >= set(sub.choices), set(sub.choices) - named


def test_docs_cli_names_every_option_of_every_fleet_command():
    """Read from the parsers themselves (launch/cli.py), not from the page's generator: every argument
    `fleet COMMAND --help` shows is in that command's section of docs/cli.md, and every option of the
    commands a user types is also in the summary at the top (the nodes' are summed up as `...`)."""
    import argparse

    from launch.cli import build_parser

    page = (ROOT / "docs" / "cli.md").read_text()
    summary = page.split("```\n", 1)[1].split("```", 1)[0]
    lines = {}  # each command's lines of the summary, its continuation lines included
    for line in summary.splitlines():
        if line.startswith("fleet "):
            name = line.split()[1]
        lines.setdefault(name, []).append(line)
    (sub,) = [a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)]
    nodes = {"hub", "plant", "vessel", "record", "leader"}
    assert nodes <= set(sub.choices) and "fleet hub|plant|vessel|record|leader ..." in summary
    for name, parser in sub.choices.items():
        section = page.split(f"\n### fleet {name}\n", 1)[1].split("\n### ", 1)[0]
        shown = [a for a in parser._actions if a.help != argparse.SUPPRESS and not isinstance(a, argparse._HelpAction)]
        for a in shown:
            assert any(f"`{o}`" in section for o in a.option_strings or [(a.metavar or a.dest).upper()]), (name, a)
            if name not in nodes and a.option_strings:
                assert any(o in "\n".join(lines[name]) for o in a.option_strings), (name, a.option_strings)
