"""The layering, read from the source with `ast`: each package imports only itself and those below it
(fleet < plant < logging_tools < launch), no module imports another in a cycle, and Zenoh is
imported only in launch/, where every process and all of the middleware live."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
LAYERS = ("fleet", "plant", "logging_tools", "launch")  # each may import the ones before it
MIDDLEWARE = ("zenoh",)


def modules() -> dict[str, Path]:
    return {".".join(p.relative_to(ROOT).with_suffix("").parts): p
            for pkg in LAYERS for p in sorted((ROOT / pkg).glob("*.py"))}


def imports_of(path: Path) -> list[tuple[int, str]]:
    """(line, imported module) of every import anywhere in the file, function-level ones included."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.extend((node.lineno, a.name) for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append((node.lineno, node.module))
            # `from fleet import messages` imports the module fleet.messages
            out.extend((node.lineno, f"{node.module}.{a.name}") for a in node.names
                       if (ROOT / node.module.replace(".", "/") / f"{a.name}.py").exists())
    return out


def violations(mods: dict[str, Path]) -> list[str]:
    bad = []
    for name, path in mods.items():
        layer = LAYERS.index(name.split(".")[0])
        for line, target in imports_of(path):
            top = target.split(".")[0]
            if top in LAYERS and LAYERS.index(top) > layer:
                bad.append(f"{path.relative_to(ROOT)}:{line}: {name.split('.')[0]} imports {target}, a layer above it")
            if top in MIDDLEWARE and name.split(".")[0] != "launch":
                bad.append(f"{path.relative_to(ROOT)}:{line}: {target} outside launch/")
    return bad


def cycles(mods: dict[str, Path]) -> list[list[str]]:
    graph = {name: sorted({t for _, t in imports_of(p) if t in mods and t != name}) for name, p in mods.items()}
    found, state = [], dict.fromkeys(graph, 0)  # 0 new, 1 on the stack, 2 done

    def visit(n: str, stack: list[str]) -> None:
        state[n] = 1
        for t in graph[n]:
            if state[t] == 1:
                found.append(stack[stack.index(t):] + [t])
            elif state[t] == 0:
                visit(t, stack + [t])
        state[n] = 2

    for n in graph:
        if state[n] == 0:
            visit(n, [n])
    return found


@pytest.mark.timeout(30)
def test_each_package_imports_only_those_below_it_and_zenoh_only_in_launch():
    assert violations(modules()) == []


@pytest.mark.timeout(30)
def test_no_module_imports_another_in_a_cycle():
    assert cycles(modules()) == []


@pytest.mark.timeout(30)
def test_the_checks_fail_on_an_upward_import_a_cycle_and_zenoh_below_launch(tmp_path, monkeypatch):
    """The layering test itself can fail: a planted upward import, a planted cycle, a planted zenoh."""
    for pkg, files in {"fleet": {"a.py": "from plant import b\nimport zenoh\n"}, "plant": {"b.py": "import fleet.a\n"},
                       "logging_tools": {}, "launch": {}}.items():
        (tmp_path / pkg).mkdir()
        for f, text in files.items():
            (tmp_path / pkg / f).write_text(text)
    monkeypatch.setattr(__import__(__name__), "ROOT", tmp_path)
    mods = modules()
    assert set(mods) == {"fleet.a", "plant.b"}
    bad = violations(mods)
    assert any("fleet imports plant.b" in v for v in bad) and any("zenoh outside launch/" in v for v in bad)
    assert cycles(mods) == [["fleet.a", "plant.b", "fleet.a"]]
