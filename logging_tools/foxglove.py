"""What a run's MCAP carries for Foxglove's 3D panel, beside the fleet's own channels.

Frames: `world` is east-north-up (x east, y north, z up), as Foxglove's 3D panel expects a
right-handed frame with z up; NED x north, y east, psi clockwise from north map to x = east,
y = north, yaw = pi/2 - psi. Each ship has its own frame `ship_<i>` (x forward, y to port, z up).

Channels (topics relative to the run, like the fleet's own):
- `foxglove/tf`: foxglove.FrameTransform, world -> ship_<i>, one message per ship and sampled state;
- `foxglove/ship/<i>/pose`: foxglove.PoseInFrame, the ship's pose in world;
- `foxglove/scene`: foxglove.SceneUpdate: the path (in world) and each ship's hull and label, drawn
  in the ship's frame with `frame_locked`, so they move with its transform. Repeated every
  SCENE_EVERY_S of simulation time, so a viewer that seeks has a recent one at hand.

The JSON Schemas here are fleetsim's own description of the subset of Foxglove's message fields
it writes (Foxglove matches messages by schema name; every field it reads is present).
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import msgspec
import numpy as np

POSE = "foxglove.PoseInFrame"
FRAME_TRANSFORM = "foxglove.FrameTransform"
SCENE_UPDATE = "foxglove.SceneUpdate"
WORLD = "world"
TF_TOPIC = "foxglove/tf"
SCENE_TOPIC = "foxglove/scene"
TOPIC_PREFIX = "foxglove/"
SCENE_EVERY_S = 10.0

_encoder = msgspec.json.Encoder()


def pose_topic(ship: int) -> str:
    return f"foxglove/ship/{ship}/pose"


def ship_frame(ship: int) -> str:
    return f"ship_{ship}"


def stamp(ns: int) -> dict[str, int]:
    """A Foxglove time: whole seconds and nanoseconds (0 <= nsec < 1e9)."""
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def enu_pose(eta: tuple[float, float, float] | Iterable[float]) -> tuple[dict, dict]:
    """A NED pose [x north, y east, psi] as a Foxglove position and orientation in `world`."""
    north, east, psi = (float(v) for v in eta)
    half = 0.5 * (math.pi / 2 - psi)
    return {"x": east, "y": north, "z": 0.0}, {"x": 0.0, "y": 0.0, "z": math.sin(half), "w": math.cos(half)}


def pose_message(ship: int, t_ns: int, eta: tuple[float, float, float]) -> bytes:
    del ship  # the topic names the ship
    position, orientation = enu_pose(eta)
    return _encoder.encode({"timestamp": stamp(t_ns), "frame_id": WORLD,
                            "pose": {"position": position, "orientation": orientation}})


def transform_message(ship: int, t_ns: int, eta: tuple[float, float, float]) -> bytes:
    position, orientation = enu_pose(eta)
    return _encoder.encode({"timestamp": stamp(t_ns), "parent_frame_id": WORLD, "child_frame_id": ship_frame(ship),
                            "translation": position, "rotation": orientation})


# The bytes of pose_message and transform_message with the numbers left out (a test checks they agree)
_POSE_TEXT = (b'{"timestamp":{"sec":%d,"nsec":%d},"frame_id":"world","pose":{"position":{"x":%b,"y":%b,"z":0.0},'
         b'"orientation":{"x":0.0,"y":0.0,"z":%b,"w":%b}}}')
_FRAME_TEXT = (b'{"timestamp":{"sec":%d,"nsec":%d},"parent_frame_id":"world","child_frame_id":"ship_%d",'
          b'"translation":{"x":%b,"y":%b,"z":0.0},"rotation":{"x":0.0,"y":0.0,"z":%b,"w":%b}}')
_HALF_PI = math.pi / 2


def pose_and_frame_messages(ships: list[int], t_ns: list[int], etas: Iterable[Iterable[float]]
                            ) -> list[tuple[bytes, bytes]]:
    """pose_message and transform_message of many ships at once: their bytes, the numbers written by
    one encoder call (each float as msgspec writes it, shortest round trip) into the messages' text."""
    numbers: list[float] = []
    for eta in etas:
        north, east, psi = (float(v) for v in eta)
        half = 0.5 * (_HALF_PI - psi)
        numbers += (east, north, math.sin(half), math.cos(half))
    text = _encoder.encode(numbers)[1:-1].split(b",") if numbers else []
    out = []
    for i, (ship, ns) in enumerate(zip(ships, t_ns, strict=True)):
        sec, nsec = ns // 1_000_000_000, ns % 1_000_000_000
        x, y, z, w = text[4 * i:4 * i + 4]
        out.append((_POSE_TEXT % (sec, nsec, x, y, z, w), _FRAME_TEXT % (sec, nsec, ship, x, y, z, w)))
    return out


def _color(rgb: tuple[int, int, int], a: float = 1.0) -> dict[str, float]:
    return {"r": rgb[0] / 255, "g": rgb[1] / 255, "b": rgb[2] / 255, "a": a}


_IDENTITY = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}
_PRIMITIVES = ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models")


def _entity(t_ns: int, frame: str, ident: str, locked: bool, **primitives: list) -> dict:
    e = {"timestamp": stamp(t_ns), "frame_id": frame, "id": ident, "lifetime": {"sec": 0, "nsec": 0},
         "frame_locked": locked, "metadata": []}
    e.update({p: primitives.get(p, []) for p in _PRIMITIVES})
    return e


def _line(kind: int, points: Iterable[tuple[float, float]], rgb: tuple[int, int, int], thickness: float,
          scale_invariant: bool) -> dict:
    return {"type": kind, "pose": _IDENTITY, "thickness": thickness, "scale_invariant": scale_invariant,
            "points": [{"x": float(x), "y": float(y), "z": 0.0} for x, y in points], "color": _color(rgb),
            "colors": [], "indices": []}


LINE_STRIP, LINE_LOOP = 0, 1


def scene_message(t_ns: int, path_north_east: np.ndarray, hull: np.ndarray | list[np.ndarray], ships: list[int],
                  colours: list[tuple[int, int, int]], labels: list[str] | None = None) -> bytes:
    """The path (N x 2 NED points) and every ship's hull (body-frame outline, x forward, y starboard: one
    for all, or one per ship) with its label ("ship <id>" unless given), each hull in its ship's frame."""
    entities = [_entity(t_ns, WORLD, "path", False,
                        lines=[_line(LINE_STRIP, ((e, n) for n, e in path_north_east), (150, 150, 150), 2.0, True)])]
    hulls = hull if isinstance(hull, list) else [hull] * len(ships)
    texts = labels if labels is not None else [f"ship {sid}" for sid in ships]
    for sid, col, h, text in zip(ships, colours, hulls, texts, strict=True):
        outline = ((bx, -by) for bx, by in h)  # starboard is -y in a z-up frame
        label = {"pose": {"position": {"x": 0.0, "y": 0.0, "z": 0.5}, "orientation": _IDENTITY["orientation"]},
                 "billboard": True, "font_size": 14.0, "scale_invariant": True, "color": _color(col),
                 "text": text}
        entities.append(_entity(t_ns, ship_frame(sid), f"ship_{sid}", True,
                                lines=[_line(LINE_LOOP, outline, col, 0.03, False)], texts=[label]))
    return _encoder.encode({"deletions": [], "entities": entities})


# -- JSON Schemas (draft 2020-12) of what is written ---------------------------------------------

def _obj(props: dict, required: list[str] | None = None) -> dict:
    return {"type": "object", "properties": props, "required": list(props) if required is None else required}


_NUM = {"type": "number"}
_TIME = _obj({"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0,
                                                                   "maximum": 999_999_999}})
_VEC = _obj({k: _NUM for k in "xyz"})
_QUAT = _obj({k: _NUM for k in "xyzw"})
_POSE = _obj({"position": _VEC, "orientation": _QUAT})
_COLOR = _obj({k: _NUM for k in "rgba"})
_LINE = _obj({"type": {"enum": [0, 1, 2]}, "pose": _POSE, "thickness": _NUM, "scale_invariant": {"type": "boolean"},
              "points": {"type": "array", "items": _VEC}, "color": _COLOR,
              "colors": {"type": "array", "items": _COLOR},
              "indices": {"type": "array", "items": {"type": "integer", "minimum": 0}}})
_TEXT = _obj({"pose": _POSE, "billboard": {"type": "boolean"}, "font_size": _NUM,
              "scale_invariant": {"type": "boolean"}, "color": _COLOR, "text": {"type": "string"}})
_ENTITY = _obj({"timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"},
                "lifetime": _obj({"sec": {"type": "integer"}, "nsec": {"type": "integer", "minimum": 0}}),
                "frame_locked": {"type": "boolean"}, "metadata": {"type": "array"},
                **{p: {"type": "array"} for p in _PRIMITIVES}},
               ["timestamp", "frame_id", "id", "lifetime", "frame_locked"])
_ENTITY["properties"]["lines"] = {"type": "array", "items": _LINE}
_ENTITY["properties"]["texts"] = {"type": "array", "items": _TEXT}


def schema(name: str) -> dict:
    body = {POSE: _obj({"timestamp": _TIME, "frame_id": {"type": "string"}, "pose": _POSE}),
            FRAME_TRANSFORM: _obj({"timestamp": _TIME, "parent_frame_id": {"type": "string"},
                                   "child_frame_id": {"type": "string"}, "translation": _VEC, "rotation": _QUAT}),
            SCENE_UPDATE: _obj({"deletions": {"type": "array"}, "entities": {"type": "array", "items": _ENTITY}},
                               ["entities"])}[name]
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": name, **body}
