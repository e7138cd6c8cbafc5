"""How fleetsim draws a ship, in every picture (Rerun replay, live view, Foxglove scene, SVG figure):
one colour per ship, readable on dark and light backgrounds, and the hull's outline."""

from __future__ import annotations

import numpy as np

from fleet.model import SHIP_MODELS

PALETTE = [(230, 60, 60), (40, 120, 230), (40, 170, 80), (240, 160, 20), (150, 80, 200), (20, 180, 190),
           (200, 90, 150), (150, 150, 40), (160, 120, 40), (140, 140, 255)]
# Cybership II's outline in body axes (x forward, y starboard), metres: 1.255 m long, 0.29 m wide
HULL = np.array(SHIP_MODELS["cybership2"].outline)
DEFAULT_MODEL = "cybership2"


def hull_outline(model: str) -> np.ndarray:
    """A hull's outline in body axes (x forward, y starboard), metres, to scale: its parameter set's."""
    return np.array(SHIP_MODELS[model].outline)


def ship_label(sid: int, model: str, name_models: bool) -> str:
    """"3", or "3 otter" where the fleet's hulls are named (any hull other than Cybership II)."""
    return f"{sid} {model}" if name_models else str(sid)


def names_models(models: list[str]) -> bool:
    """Whether a picture names each ship's hull: a fleet of Cybership II alone is drawn as it always was."""
    return any(m != DEFAULT_MODEL for m in models)


def colour(i: int) -> tuple[int, int, int]:
    return PALETTE[i % len(PALETTE)]


def shade(col: tuple[int, int, int], f: float) -> tuple[int, int, int]:
    """The colour mixed towards white by f (0 <= f <= 1)."""
    if not 0.0 <= f <= 1.0:
        raise ValueError(f"shade {f} not in [0, 1]")
    return tuple(int(round(c + f * (255 - c))) for c in col)
