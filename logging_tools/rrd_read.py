"""Read a Rerun .rrd back with Rerun's own API (no viewer): per-entity component arrays by step."""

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
