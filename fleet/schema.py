"""The scenario schema read as data: what type a field path (`$.faults[0].kind`) has, which names and
values are valid there, the nearest one to a mistyped name, and the line of a TOML text a path is
on. The error messages of `fleet.scenario_toml` and the generated reference
(docs/scenario-reference.md) are both made from it, so neither keeps a list of its own.
"""

from __future__ import annotations

import difflib
import re
import types
import typing
from typing import Annotated, Literal

import msgspec

PathPart = str | int


def strip(tp: object) -> object:
    """The type without its annotation and without `| None`."""
    if typing.get_origin(tp) is Annotated:
        tp = typing.get_args(tp)[0]
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return strip(args[0])
    return tp


def variants(tp: object) -> list[type] | None:
    """The Structs of a tagged union (e.g. the fault kinds), or None if `tp` is not one."""
    tp = strip(tp)
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if all(isinstance(a, type) and issubclass(a, msgspec.Struct) for a in args):
            return list(args)
    return None


def tag_of(cls: type) -> tuple[str, str] | None:
    """(tag field, tag) of a tagged Struct, e.g. ("kind", "freeze")."""
    cfg = cls.__struct_config__  # type: ignore[attr-defined]
    return (cfg.tag_field, cfg.tag) if cfg.tag_field else None


def field_names(cls: type) -> list[str]:
    tag = tag_of(cls)
    return ([tag[0]] if tag else []) + list(cls.__struct_fields__)  # type: ignore[attr-defined]


def parse_path(path: str) -> list[PathPart]:
    """`$.faults[0].kind` -> ["faults", 0, "kind"]."""
    return [int(i) if i else name for name, i in re.findall(r"\.([A-Za-z_][A-Za-z0-9_]*)|\[(\d+)\]", path)]


def _pick(tp: object, raw: object) -> object:
    """A tagged union narrowed to the variant the raw table names, else unchanged."""
    vs = variants(tp)
    if vs and isinstance(raw, dict):
        for cls in vs:
            tag = tag_of(cls)
            if tag and raw.get(tag[0]) == tag[1]:
                return cls
    return tp


def type_at(root: type, parts: list[PathPart], raw: object) -> object | None:
    """The type at `parts` under `root`, a tagged union resolved by the raw (decoded TOML) data; None
    if the path leaves the schema."""
    tp: object = root
    for part in parts:
        tp = strip(_pick(tp, raw))
        origin = typing.get_origin(tp)
        if isinstance(part, int):
            if origin is list:
                tp = typing.get_args(tp)[0]
            elif origin is tuple:
                args = typing.get_args(tp)
                tp = args[part] if part < len(args) else None
            else:
                return None
            raw = raw[part] if isinstance(raw, list) and part < len(raw) else None
            continue
        if not (isinstance(tp, type) and issubclass(tp, msgspec.Struct)):
            return None
        hints = typing.get_type_hints(tp, include_extras=True)
        tag = tag_of(tp)
        if tag and part == tag[0]:
            return Literal[tag[1]]
        if part not in hints:
            return None
        tp = hints[part]
        raw = raw.get(part) if isinstance(raw, dict) else None
    return _pick(tp, raw)


def choices(root: type, parts: list[PathPart], raw: object) -> list[str]:
    """The valid values of an enum or of a union's tag at `parts` (`$.timing.mode`, `$.path.kind`)."""
    parent = type_at(root, parts[:-1], None) if parts else None
    vs = variants(parent) if parent is not None else None
    if vs and parts[-1] == tag_of(vs[0])[0]:  # type: ignore[index]
        return [tag_of(c)[1] for c in vs]  # type: ignore[index]
    tp = type_at(root, parts, raw)
    tp = strip(tp) if tp is not None else None
    if typing.get_origin(tp) is Literal:
        return [str(a) for a in typing.get_args(tp)]
    return []


def fields_at(root: type, parts: list[PathPart], raw: object) -> list[str]:
    """The field names of the table at `parts` (the variant its tag names, for a tagged union)."""
    tp = type_at(root, parts, raw)
    tp = strip(tp) if tp is not None else None
    if isinstance(tp, type) and issubclass(tp, msgspec.Struct):
        return field_names(tp)
    vs = variants(tp) if tp is not None else None
    return sorted({n for c in vs for n in field_names(c)}) if vs else []


def nearest(word: str, candidates: list[str]) -> str | None:
    """The candidate a mistyped `word` most likely meant, or None if none is close."""
    close = difflib.get_close_matches(word, candidates, n=1, cutoff=0.6)
    if not close:
        close = difflib.get_close_matches(word.lower(), [c.lower() for c in candidates], n=1, cutoff=0.6)
        close = [c for c in candidates if c.lower() == close[0]] if close else []
    return close[0] if close else None


# -- where a path is in a TOML text ---------------------------------------------------------------------

_HEADER = re.compile(r"^\s*(\[\[?)\s*([A-Za-z0-9_\-. \"']+?)\s*\]\]?\s*(#.*)?$")
_KEY = re.compile(r"^\s*([A-Za-z0-9_\-. \"']+?)\s*=")


def _keys(dotted: str) -> list[str]:
    return [k.strip().strip("\"'") for k in dotted.split(".")]


def _depth(value: str) -> int:
    """Open brackets left by a value (strings and comments skipped): > 0 while a multi-line array goes on."""
    depth, quote = 0, ""
    for ch in value:
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch == "#":
            break
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
    return depth


def line_of(text: str, parts: list[PathPart]) -> int | None:
    """The 1-based line of a TOML text that holds the deepest part of `parts` it writes out: the key's
    line, else its table's header; None if nothing of it is there."""
    table: list[PathPart] = []
    counts: dict[tuple[str, ...], int] = {}
    best, best_len, depth = None, 0, 0
    for n, line in enumerate(text.splitlines(), 1):
        if depth > 0:
            depth += _depth(line)
            continue
        here: list[PathPart] | None = None
        m = _HEADER.match(line)
        if m:
            keys = _keys(m.group(2))
            if m.group(1) == "[[":
                i = counts.get(tuple(keys), 0)
                counts[tuple(keys)] = i + 1
                table = [*keys, i]
            else:
                table = list(keys)
            here = table
        else:
            k = _KEY.match(line)
            if k:
                here = [*table, *_keys(k.group(1))]
                depth = _depth(line[k.end():])
        if here is not None and len(here) > best_len and parts[:len(here)] == here:
            best, best_len = n, len(here)
    return best
