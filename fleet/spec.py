"""The building blocks of every scenario table: a frozen msgspec Struct that refuses unknown fields,
and the vector and matrix shapes the fields use. `fleet.scenario` and `fleet.faults` both build on it."""

from __future__ import annotations

from typing import Annotated

import msgspec

Pos = Annotated[float, msgspec.Meta(gt=0.0)]
Vec2 = tuple[float, float]
Vec3 = tuple[float, float, float]
Mat3 = tuple[Vec3, Vec3, Vec3]


class Spec(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """One table of a scenario file: a misspelt field is an error, not a silently ignored line."""
