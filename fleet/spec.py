"""The building blocks of every scenario table: a frozen msgspec Struct that refuses unknown fields,
the vector and matrix shapes the fields use, and what each field means (`Doc`: its meaning, unit,
rule and an example, in the field's annotation). `fleet.scenario` and `fleet.faults` both build on it.

A field's rule lives in its annotation once: `fleet.validation` applies every `Range` it finds there,
and the scenario reference (docs/scenario-reference.md, `docs/gen_reference.py`) prints the same
objects, so the page cannot say a rule the code does not check.
"""

from __future__ import annotations

import functools
import math
import typing
from dataclasses import dataclass
from typing import Annotated

import msgspec


@dataclass(frozen=True)
class Range:
    """A number's (or, with `each`, every component's) bounds: `low`/`high` None for unbounded, each
    closed or open. `why` is said after the rule in the error (`(the leader never stops)`)."""

    low: float | None = None
    high: float | None = None
    low_closed: bool = False
    high_closed: bool = False
    unit_word: str = ""  # said after the bound in the error: ">= 1024 bytes"
    why: str = ""
    each: str = ""  # a vector: the name of one component in the error ("axis limit")

    @property
    def text(self) -> str:
        """The rule as the documentation says it (`> 0`, `in (0, 1]`, `every axis limit > 0`)."""
        return f"every {self.each} {self.bound}" if self.each else self.bound

    @property
    def bound(self) -> str:
        unit = f" {self.unit_word}" if self.unit_word else ""
        if self.low is not None and self.high is not None:
            lo, hi = "[" if self.low_closed else "(", "]" if self.high_closed else ")"
            return f"in {lo}{_num(self.low)}, {_num(self.high)}{hi}{unit}"
        if self.low is not None:
            return f"{'>=' if self.low_closed else '>'} {_num(self.low)}{unit}"
        if self.high is not None:
            return f"{'<=' if self.high_closed else '<'} {_num(self.high)}{unit}"
        return "any number"

    def holds(self, v: float) -> bool:
        if not math.isfinite(v):
            return False
        if self.low is not None and not (v >= self.low if self.low_closed else v > self.low):
            return False
        return self.high is None or (v <= self.high if self.high_closed else v < self.high)

    def problem(self, value: object) -> str | None:
        """Why `value` breaks the rule (the error's text after the field), or None."""
        if value is None:
            return None  # an optional field left out
        if self.each:
            if all(self.holds(float(v)) for v in value):  # type: ignore[attr-defined]
                return None
            return f"every {self.each} must be {self.bound}"
        if self.holds(float(value)):  # type: ignore[arg-type]
            return None
        why = f" {self.why}" if self.why else ""
        return f"must be {self.bound}{why}, got {value}"


POSITIVE = Range(low=0.0)

# Bounds `fleet.validation` checks across fields, here so that the fields' words (`Doc.also`) say them.
MIN_PATH_SPEED = 1e-2  # |p'| bound for assumption A.1, m per unit of path parameter
MAX_STEPS = 10_000_000  # 28 h at dt = 0.01 s; a run keeps every step's state in memory
MAX_SHIPS = 1000  # a fleet larger than this is not a formation one machine can simulate
MAX_NAME = 64  # characters of a scenario's or a run's name


def _num(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else repr(x)


@dataclass(frozen=True)
class Doc:
    """What a field means, for people and for the checks: `text` what it is, `unit` (SI; '' for a pure
    number), `rule` the `Range` `fleet.validation` applies, `also` the rules across fields it checks
    in code (said in words here, next to the field), `example` a value (default: the field's default)."""

    text: str
    unit: str = ""
    rule: Range | None = None
    also: str = ""
    example: object = None


Pos = Annotated[float, msgspec.Meta(gt=0.0)]
Vec2 = tuple[float, float]
Vec3 = tuple[float, float, float]
Mat3 = tuple[Vec3, Vec3, Vec3]


class Spec(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """One table of a scenario file: a misspelt field is an error, not a silently ignored line."""


@functools.cache
def field_docs(cls: type) -> dict[str, tuple[object, Doc | None]]:
    """Each field of a Spec: its type (without the annotation) and its `Doc`, or None."""
    out: dict[str, tuple[object, Doc | None]] = {}
    hints = typing.get_type_hints(cls, include_extras=True)
    for name in cls.__struct_fields__:  # type: ignore[attr-defined]
        tp, doc = hints[name], None
        if typing.get_origin(tp) is Annotated:
            doc = next((m for m in tp.__metadata__ if isinstance(m, Doc)), None)
        out[name] = (tp, doc)
    return out


def rule_problems(value: object, field: str = "") -> typing.Iterator[tuple[str, str]]:
    """(field, rule broken) for every field anywhere in `value` whose `Doc.rule` it breaks, in field order."""
    if isinstance(value, Spec):
        for name, (_, doc) in field_docs(type(value)).items():
            v = getattr(value, name)
            path = f"{field}.{name}" if field else name
            if doc is not None and doc.rule is not None:
                problem = doc.rule.problem(v)
                if problem:
                    yield path, problem
            yield from rule_problems(v, path)
    elif isinstance(value, list):
        for i, v in enumerate(value):
            yield from rule_problems(v, f"{field}[{i}]")
