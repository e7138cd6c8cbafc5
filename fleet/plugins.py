"""Controllers users bring (docs/plugins.md): `[[ships]] controller = "package.module:Factory"` or
`"path/to/file.py:Factory"`, loaded here, and every answer checked before it leaves the vessel.

The contract: `Factory(ship_id: int, scenario: dict)` returns an object whose
`answer(step: int, t: float, eta: list[float], nu: list[float]) -> list[float]` gives tau = [X, Y, N]
(N, N, N m; body frame; Y = 0 on a hull without a sway actuator) and whose optional
`telemetry() -> dict[str, float]` is recorded with the ship's guidance. Anything else a plug-in does
(fails to import, raises, answers the wrong shape, a non-finite number, a thrust no actuator of the
hull could give) is a `PluginError`, which stops its vessel: no such command is ever sent.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import math
import re
import sys
from collections.abc import Callable
from pathlib import Path

BUILT_IN = ("guided", "guided_underactuated")
EXTERNAL = "external"  # a process of the user's own speaks the wire contract for this ship (docs/plugins.md)
MAX_TELEMETRY = 32  # fields a plug-in's telemetry() may give per step
_NAME = re.compile(r"[A-Za-z0-9_.\-]+")
MAX_TELEMETRY_NAME = 32  # characters of one telemetry field's name (32 of 32 fit a guidance message)


class PluginError(Exception):
    """A plug-in controller that cannot be used: its ship, its spec and what went wrong, in one line."""

    def __init__(self, ship: int, spec: str, what: str):
        super().__init__(f"ship {ship}'s controller plug-in {spec!r} {what}")
        self.ship, self.spec, self.what = ship, spec, what


def is_plugin(controller: str | None) -> bool:
    """Whether a ship's `controller` names a plug-in (a `module:Factory` or `file.py:Factory` spec)."""
    return controller is not None and controller not in BUILT_IN and controller != EXTERNAL


def split_spec(spec: str) -> tuple[str, str] | None:
    """(module or file, factory name) of a well-formed spec, else None. The last ':' splits, so that
    a Windows-style drive letter stays in the path."""
    where, sep, name = spec.rpartition(":")
    if not sep or not where or not name.isidentifier():
        return None
    if where.endswith(".py"):
        return where, name
    if all(part.isidentifier() for part in where.split(".")):
        return where, name
    return None


def spec_problem(spec: str) -> str | None:
    """Why `spec` is not a controller's form (the words of the scenario error), or None."""
    if spec in BUILT_IN or spec == EXTERNAL or split_spec(spec) is not None:
        return None
    return (f"must be \"guided\", \"guided_underactuated\", \"external\", \"package.module:Factory\" or "
            f"\"file.py:Factory\", got {spec!r}")


def resolved(spec: str, base: Path) -> str:
    """The spec with a relative `file.py` made absolute against `base` (the scenario file's directory)."""
    parts = split_spec(spec)
    if parts is None or not parts[0].endswith(".py") or Path(parts[0]).is_absolute():
        return spec
    return f"{(base / parts[0]).resolve()}:{parts[1]}"


def load_factory(ship: int, spec: str) -> Callable:
    """The factory a spec names, imported (a file: as a module of its own name, once per process)."""
    parts = split_spec(spec)
    if parts is None:
        raise PluginError(ship, spec, "is not of the form module:Factory or file.py:Factory")
    where, name = parts
    try:
        if where.endswith(".py"):
            path = Path(where)
            if not path.is_file():
                raise PluginError(ship, spec, f"does not load: no such file {path}")
            mod_name = "fleet_plugin_" + hashlib.sha256(str(path.resolve()).encode()).hexdigest()[:16]
            module = sys.modules.get(mod_name)
            if module is None:
                loader_spec = importlib.util.spec_from_file_location(mod_name, path)
                if loader_spec is None or loader_spec.loader is None:
                    raise PluginError(ship, spec, f"does not load: {path} is not a Python module")
                module = importlib.util.module_from_spec(loader_spec)
                sys.modules[mod_name] = module  # (dataclasses and pickling look their module up)
                try:
                    loader_spec.loader.exec_module(module)
                except BaseException:
                    del sys.modules[mod_name]
                    raise
        else:
            module = importlib.import_module(where)
    except PluginError:
        raise
    except Exception as exc:  # noqa: BLE001 - whatever the user's module raises while importing
        raise PluginError(ship, spec, f"does not import: {_said(exc)}") from None
    factory = getattr(module, name, None)
    if factory is None:
        raise PluginError(ship, spec, f"does not load: {where} has no attribute {name!r}")
    if not callable(factory):
        raise PluginError(ship, spec, f"does not load: {where}.{name} is not callable")
    return factory


def telemetry_name_ok(name: object) -> bool:
    """A telemetry field's name: 1 to MAX_TELEMETRY_NAME letters, digits, '_', '.' or '-' (it names a
    series in the replay, so no '/' that would place it elsewhere)."""
    return isinstance(name, str) and 0 < len(name) <= MAX_TELEMETRY_NAME and bool(_NAME.fullmatch(name))


def _said(exc: BaseException) -> str:
    """An exception as one short line: its type and its first line."""
    text = str(exc).strip().splitlines()
    first = text[0][:200] if text else ""
    return f"{type(exc).__name__}: {first}" if first else type(exc).__name__


class Plugin:
    """One ship's plug-in controller, made by its factory, each answer and telemetry checked."""

    def __init__(self, ship: int, spec: str, scenario: dict, sway: bool, bound: tuple[float, float, float]):
        self.ship, self.spec, self.scenario, self.sway, self.bound = ship, spec, scenario, sway, bound
        self.obj: object | None = None
        self._telemetry: Callable | None = None

    def _start(self) -> None:
        """Import it and call its factory: at its vessel's first answer, so that a plug-in failing there
        stops its vessel at that step, as any later failure does, in both engines alike."""
        factory = load_factory(self.ship, self.spec)
        try:
            obj = factory(self.ship, self.scenario)
        except Exception as exc:  # noqa: BLE001
            raise self.fail(f"raised in its factory: {_said(exc)}") from None
        if not callable(getattr(obj, "answer", None)):
            raise self.fail("made an object without an answer(step, t, eta, nu) method")
        tel = getattr(obj, "telemetry", None)
        self.obj, self._telemetry = obj, (tel if callable(tel) else None)

    def fail(self, what: str) -> PluginError:
        return PluginError(self.ship, self.spec, what)

    def answer(self, step: int, t: float, eta: list[float], nu: list[float]) -> tuple[float, float, float]:
        """tau = (X, Y, N) the plug-in answers the state with, checked: three finite real numbers, no
        sway force from a hull without a sway actuator, within the hull's physical bound."""
        if self.obj is None:
            self._start()
        try:
            out = self.obj.answer(step, t, list(eta), list(nu))
        except Exception as exc:  # noqa: BLE001
            raise self.fail(f"raised in answer at step {step}: {_said(exc)}") from None
        try:
            tau = tuple(out)
            ok = len(tau) == 3 and all(isinstance(x, int | float) and not isinstance(x, bool) for x in tau)
        except TypeError:
            ok = False
        if not ok:
            raise self.fail(f"answered step {step} with {_shown(out)}, not a list of three numbers [X, Y, N]")
        tau = (float(tau[0]), float(tau[1]), float(tau[2]))
        if not all(math.isfinite(x) for x in tau):
            raise self.fail(f"answered step {step} with a non-finite number {list(tau)}")
        if not self.sway and tau[1] != 0.0:
            raise self.fail(f"answered step {step} with a sway force Y = {tau[1]:g} N the hull cannot make "
                            "(Y must be 0)")
        if not all(abs(x) <= b for x, b in zip(tau, self.bound, strict=True)):
            raise self.fail(f"answered step {step} with tau = {list(tau)}, beyond the hull's physical bound "
                            f"{[round(b) for b in self.bound]}")
        return tau

    def telemetry(self, step: int) -> dict[str, float] | None:
        """Its telemetry of the step just answered (None: it has no telemetry() or gave nothing)."""
        if self._telemetry is None:
            return None
        try:
            d = self._telemetry()
        except Exception as exc:  # noqa: BLE001
            raise self.fail(f"raised in telemetry at step {step}: {_said(exc)}") from None
        if not isinstance(d, dict) or len(d) > MAX_TELEMETRY:
            raise self.fail(f"gave telemetry {_shown(d)} at step {step}, not a dict of at most {MAX_TELEMETRY} "
                            "names to numbers")
        out: dict[str, float] = {}
        for k, v in d.items():
            if not telemetry_name_ok(k):
                raise self.fail(f"gave a telemetry name {_shown(k)} at step {step}, not 1 to {MAX_TELEMETRY_NAME} "
                                "letters, digits, '_', '.' or '-'")
            if not (isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)):
                raise self.fail(f"gave telemetry {k} = {_shown(v)} at step {step}, not a finite number")
            out[k] = float(v)
        return out or None


def _shown(v: object) -> str:
    text = repr(v)
    return text if len(text) <= 80 else text[:77] + "..."
