"""Test helper: read a Rerun .rrd back with Rerun's own API (no viewer): per-entity component arrays by step,
static components, packed colours."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def read_component(path: str | Path, entity: str, component: str) -> tuple[np.ndarray, np.ndarray]:
    """(steps, values) of one component of one entity, rows sorted by step; values (rows, k)."""
    import pyarrow as pa
    import pyarrow.compute as pc
    from rerun.chunk import RrdReader

    steps, vals = [], []
    for c in RrdReader(str(path)).stream().to_chunks():
        if c.entity_path != entity or c.is_static:
            continue
        rb = c.to_record_batch()
        if component not in rb.schema.names:
            continue
        col = rb.column(component)
        ok = pc.is_valid(col)
        col = col.filter(ok)
        flat = col.flatten()
        if pa.types.is_fixed_size_list(flat.type) or pa.types.is_list(flat.type):
            flat = flat.flatten()
        arr = flat.to_numpy(zero_copy_only=False)
        steps.append(rb.column("step").filter(ok).to_numpy())
        vals.append(arr.reshape(len(steps[-1]), -1))
    if not steps:
        return np.zeros(0, int), np.zeros((0, 0))
    s = np.concatenate(steps)
    v = np.concatenate(vals)
    order = np.argsort(s, kind="stable")
    return s[order], v[order]


def entity_paths(path: str | Path) -> set[str]:
    from rerun.chunk import RrdReader

    return {c.entity_path for c in RrdReader(str(path)).stream().to_chunks()}


def read_static(path: str | Path, entity: str, component: str) -> np.ndarray:
    """The static value of one component of one entity (the last one logged), flattened; empty if none."""
    import pyarrow as pa
    from rerun.chunk import RrdReader

    out = np.zeros(0)
    for c in RrdReader(str(path)).stream().to_chunks():
        if c.entity_path != entity or not c.is_static:
            continue
        rb = c.to_record_batch()
        if component not in rb.schema.names:
            continue
        flat = rb.column(component).flatten()
        if pa.types.is_fixed_size_list(flat.type) or pa.types.is_list(flat.type):
            flat = flat.flatten()
        out = flat.to_numpy(zero_copy_only=False)
    return out


def rgba(packed: np.ndarray) -> np.ndarray:
    """Rerun's packed 0xRRGGBBAA colours as (n, 4) uint8 rows."""
    p = np.asarray(packed, dtype=np.uint32).reshape(-1)
    return np.stack([(p >> 24) & 0xFF, (p >> 16) & 0xFF, (p >> 8) & 0xFF, p & 0xFF], axis=-1).astype(np.uint8)


def colours_by_entity(path: str | Path) -> dict[str, np.ndarray]:
    """Every colour any entity carries (static or by time, of any archetype), as (n, 4) uint8 RGBA rows."""
    import pyarrow as pa
    import pyarrow.compute as pc
    from rerun.chunk import RrdReader

    out: dict[str, list[np.ndarray]] = {}
    for c in RrdReader(str(path)).stream().to_chunks():
        rb = c.to_record_batch()
        for name in rb.schema.names:
            if not name.endswith(":colors"):
                continue
            col = rb.column(name)
            col = col.filter(pc.is_valid(col)).flatten()
            if pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type):
                col = col.flatten()
            out.setdefault(c.entity_path, []).append(rgba(col.to_numpy(zero_copy_only=False)))
    return {k: np.concatenate(v) for k, v in out.items()}


def temporal_rows(path: str | Path) -> dict[tuple[str, str], list[tuple[int, int, object]]]:
    """(entity, component) -> [(step, sim_time ns, value as Python lists)] of every row logged on the
    timelines (static data left out), in file order."""
    import pyarrow as pa
    from rerun.chunk import RrdReader

    out: dict[tuple[str, str], list[tuple[int, int, object]]] = {}
    for c in RrdReader(str(path)).stream().to_chunks():
        if c.is_static:
            continue
        rb = c.to_record_batch()
        if "step" not in rb.schema.names:
            continue
        steps = rb.column("step").to_pylist()
        has_t = "sim_time" in rb.schema.names
        ns = rb.column("sim_time").cast(pa.int64()).to_pylist() if has_t else [None] * len(steps)
        for name in rb.schema.names:
            if ":" not in name:
                continue
            vals = rb.column(name).to_pylist()
            rows = out.setdefault((c.entity_path, name), [])
            rows += [(s, t, v) for s, t, v in zip(steps, ns, vals, strict=True) if v is not None]
    return out


def clear_steps(path: str | Path, entity: str) -> np.ndarray:
    """The steps at which a `Clear` was logged on one entity (a hole in its time series), sorted."""
    steps, _ = read_component(path, entity, "Clear:is_recursive")
    return steps


def text_log(path: str | Path, entity: str = "/events") -> list[tuple[int, str, str]]:
    """(step, level, text) of every TextLog row of one entity, by step."""
    rows = temporal_rows(path)
    text = rows.get((entity, "TextLog:text"), [])
    level = rows.get((entity, "TextLog:level"), [])  # logged with the text, row for row
    out = [(s, lv[2][0], v[0]) for (s, _, v), lv in zip(text, level, strict=True)]
    return sorted(out, key=lambda r: r[0])


def properties(path: str | Path, name: str) -> dict[str, str]:
    """The recording property `name` (`RecordingStream.send_property`) as field -> text."""
    from rerun.chunk import RrdReader

    out: dict[str, str] = {}
    for c in RrdReader(str(path)).stream().to_chunks():
        if c.entity_path != f"/__properties/{name}":
            continue
        rb = c.to_record_batch()
        for col in rb.schema.names:
            if col.startswith("rerun."):
                continue
            v = rb.column(col).to_pylist()[-1]
            out[col] = v[0] if isinstance(v, list) and len(v) == 1 else v
    return out


def recording_name(path: str | Path) -> str | None:
    from rerun.chunk import RrdReader

    name = None
    for c in RrdReader(str(path)).stream().to_chunks():
        rb = c.to_record_batch()
        if c.entity_path == "/__properties" and "RecordingInfo:name" in rb.schema.names:
            name = rb.column("RecordingInfo:name").to_pylist()[-1][0]
    return name


def blueprint_views(path: str | Path) -> dict[str, dict[str, object]]:
    """The default blueprint's views by display name: their class, origin, the time axis' view
    range and the visible time ranges, as stored in the file."""
    from rerun.chunk import RrdReader

    r = RrdReader(str(path))
    by_path: dict[str, dict[str, object]] = {}
    for store in r.blueprints():
        for c in r.stream(store=store).to_chunks():
            rb = c.to_record_batch()
            base = c.entity_path.split("/TimeAxis")[0].split("/VisibleTimeRanges")[0]
            row = by_path.setdefault(base, {})
            for col, key in (("ViewBlueprint:display_name", "name"), ("ViewBlueprint:class_identifier", "class"),
                             ("ViewBlueprint:space_origin", "origin"), ("TimeAxis:view_range", "view_range"),
                             ("VisibleTimeRanges:ranges", "time_ranges")):
                if col in rb.schema.names:
                    v = rb.column(col).to_pylist()[-1]
                    row[key] = v[0] if isinstance(v, list) and len(v) == 1 and key != "time_ranges" else v
    return {str(v["name"]): v for k, v in by_path.items() if k.startswith("/view/") and "name" in v}
