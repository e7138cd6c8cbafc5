"""Messages between processes (docs/architecture.md): msgspec Structs encoded as JSON, one schema version.

Field names are a contract read by other tools: add fields, rename none. A non-finite number is an
error at the sender (JSON has no NaN); `encode` refuses it instead of writing a silent null.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

import msgspec

SCHEMA_VERSION = 1
Vec3 = Annotated[tuple[float, float, float], msgspec.Meta(description="3-vector")]


class ShipState(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Plant -> vessel: the sampled state of one ship at step k."""

    version: int
    ship: int
    step: int
    t: float
    eta: Vec3  # [x north, y east, psi]
    nu: Vec3  # [u, v, r]
    # the tau the plant held over the step that led to this state (after saturation and link
    # faults) and which axes the plant clipped: what conditional integration of b_hat needs
    tau_applied: Vec3 = (0.0, 0.0, 0.0)
    saturated: tuple[bool, bool, bool] = (False, False, False)
    # with a [sea] only (absent, not null, without one: docs/sea.md): the earth-fixed force and
    # moment the sea puts on the ship as the law's model sees it, what b_hat estimates
    # (fleet.sea.equivalent_force), and the water's earth-fixed velocity [north, east] at the ship
    b_env: Vec3 | msgspec.UnsetType = msgspec.UNSET
    current: tuple[float, float] | msgspec.UnsetType = msgspec.UNSET


class Command(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Vessel -> plant: thrust answering the state of the same step."""

    version: int
    ship: int
    step: int
    t: float
    tau: Vec3  # [X, Y, N]


class Guidance(msgspec.Struct, frozen=True, forbid_unknown_fields=True, omit_defaults=True):
    """Vessel -> recorder: the law's internal signals. V_g is the part of eq. (7) a vessel can evaluate,
    (z_psi^2 + z_nu^T M z_nu)/2; the b~ term needs the true b, which only the plant knows.

    The underactuated controller (docs/underactuated.md) also sends the fields from `sideslip` to `thrust` (absent,
    not null, from the fully actuated law); its psi_d is the filtered heading psi_f, its z_nu
    (z_u, v - alpha_v, z_r) and its V_g the part of its own CLF a vessel can evaluate. Under
    `[sensors]` every law also sends eta_measured and nu_measured (absent otherwise)."""

    version: int
    ship: int
    step: int
    t: float
    varpi_1: float
    varpi_c: float
    s_tilde: float
    e_tilde: float
    omega_tilde: float
    z_psi: float
    z_nu: Vec3
    b_hat: Vec3
    chi_d: float
    U_dm: float
    psi_d: float
    V_g: float
    tau: Vec3
    sideslip: float | None = None  # beta = atan2(v, max(u, u_min)), rad
    psi_cmd: float | None = None  # the heading command before the filter
    r_f: float | None = None  # the filtered heading's rate
    w_hat: float | None = None  # the sway-momentum observer, kg m/s
    beta_hat: float | None = None  # "alos": the sideslip estimate, rad
    U_d: float | None = None  # |alpha_v^I|, m/s
    thrust: tuple[float, float] | None = None  # (port, starboard) propeller thrusts asked, N
    telemetry: dict[str, float] | None = None  # a plug-in controller's own telemetry() (docs/plugins.md)
    # with [sensors] (docs/sea.md): the state the law read, measured (the plant's state key has the truth)
    eta_measured: Vec3 | None = None
    nu_measured: Vec3 | None = None


class Leader(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Leader -> every vessel (strategic path following): the virtual leader at step k. U_dot is the
    left limit k_L (U_target_prev - U) (the target held over the step that led here); U_target is the
    target the leader heads for from step k on given what it knew; lag is the weakest link's lag and
    members the ships whose feedback it was computed from."""

    version: int
    step: int
    t: float
    varpi_1: float
    U: float
    U_dot: float
    U_target: float
    lag: float
    members: list[int]


class Feedback(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Vessel i -> leader: omega_tilde = varpi_c - varpi_1 at step k (the values the law used), and
    the vessel's own copy of (varpi_1, U), from which a restarted leader rebuilds."""

    version: int
    ship: int
    step: int
    t: float
    omega_tilde: float
    varpi_c: float
    varpi_1: float
    U: float
    p: tuple[float, float]  # the ship's position (north, east) at step k: what the range model needs


class Clock(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    version: int
    step: int
    t: float
    mode: Literal["lockstep", "realtime"]


class Event(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Something that happened: run_started, run_ended, fault, member_lost, member_rejoined,
    stale, bad_message, ... `detail` is free text or a small JSON object."""

    version: int
    t: float
    kind: str
    ship: int | None
    detail: dict | str = ""
    step: int | None = None


NODE_COUNTS = "node_counts"  # the event kind each node leaves its own counts in (detail: {"node": name, ...})


class StepStats(msgspec.Struct, frozen=True):
    """Plant -> recorder (realtime mode and faults): per-step timing and health of the fleet."""

    version: int
    step: int
    t: float
    late: bool
    stale: list[int]
    lost: list[int]
    latency_ms: list[float]  # state publish -> command receive, per answer received during this step
    ships: list[int]  # the ship of each answer
    answered: list[int] = []  # the step each answer answers (< step: a late answer)


MESSAGE_TYPES: dict[str, type[msgspec.Struct]] = {
    "state": ShipState,
    "cmd": Command,
    "guidance": Guidance,
    "clock": Clock,
    "events": Event,
    "stats": StepStats,
    "leader": Leader,
    "feedback": Feedback,
}

_encoder = msgspec.json.Encoder()
_decoders = {name: msgspec.json.Decoder(t) for name, t in MESSAGE_TYPES.items()}


class DivergedError(ValueError):
    """The simulation has blown up: a number no sender may send."""


class NonFiniteError(DivergedError):
    pass


class ImplausibleThrust(DivergedError):
    """A command beyond the hull's physical bound (fleet.model.command_bound)."""


def never_sent(exc: DivergedError) -> str:
    return "no such command is ever sent" if isinstance(exc, ImplausibleThrust) else "no non-finite number is ever sent"


def _check_finite(value: object, path: str) -> None:
    if isinstance(value, float):
        if not math.isfinite(value):
            raise NonFiniteError(f"non-finite number {value!r} in `{path}`")
    elif isinstance(value, tuple | list):
        for i, v in enumerate(value):
            _check_finite(v, f"{path}[{i}]")
    elif isinstance(value, dict):
        for k, v in value.items():
            _check_finite(v, f"{path}.{k}")


# no field may be null: a null is a non-finite number
_NO_NULLS = (ShipState, Command, Guidance, Clock, Leader, Feedback)
_NO_NULLS_SET = frozenset(_NO_NULLS)


def encode(msg: msgspec.Struct) -> bytes:
    """JSON bytes of a message; raises NonFiniteError rather than sending NaN as null.

    msgspec writes a non-finite float as `null`; in the messages that have no nullable field a
    `null` in the output can only be that, so the per-field check runs only when one is there."""
    data = _encoder.encode(msg)
    if isinstance(msg, _NO_NULLS) and b"null" not in data:
        return data
    for name in msg.__struct_fields__:
        _check_finite(getattr(msg, name), f"{type(msg).__name__}.{name}")
    return data


def encode_many(msgs: list[msgspec.Struct]) -> list[bytes]:
    """`encode` of each message, the same bytes and the same refusal, with the check for a `null`
    made once over the lot (a step's hundreds of messages): only a batch that has one looks at
    each message on its own."""
    enc = _encoder.encode
    datas = [enc(msg) for msg in msgs]
    if b"null" in b"".join(datas) or not _NO_NULLS_SET.issuperset(map(type, msgs)):
        return [encode(msg) for msg in msgs]
    return datas


# The largest payload each kind may have: well above what the biggest fleet sends (events and stats
# carry per-ship tables), far below what could hurt a node. Kinds not listed get DEFAULT_MAX_PAYLOAD.
MAX_PAYLOAD = {"state": 1024, "cmd": 1024, "guidance": 4096, "clock": 512,
               "events": 1 << 20, "stats": 1 << 20}
DEFAULT_MAX_PAYLOAD = 4096
MAX_DETAIL_DEPTH = 4  # an event's detail is a small JSON object: {"bad_messages": {"cmd": {...}}} at most
BAD_REASONS = ("oversized", "undecodable", "too_deep", "wrong_schema", "non_finite")


class BadMessage(ValueError):
    """A payload that is not a valid message of its kind; `reason` is one of BAD_REASONS."""

    def __init__(self, kind: str, reason: str, text: str):
        super().__init__(f"bad {kind} message ({reason}): {text}")
        self.kind = kind
        self.reason = reason


def _depth(value: object, limit: int) -> bool:
    """True if `value` nests no deeper than `limit` containers."""
    if isinstance(value, dict):
        return limit > 0 and all(_depth(v, limit - 1) for v in value.values())
    if isinstance(value, list | tuple):
        return limit > 0 and all(_depth(v, limit - 1) for v in value)
    return True


def max_payload(kind: str) -> int:
    return MAX_PAYLOAD.get(kind, DEFAULT_MAX_PAYLOAD)


def decode(kind: str, data: bytes) -> msgspec.Struct:
    """The message of channel kind `kind` ('state', 'cmd', ...) in `data`, or BadMessage: the only
    exception any payload can raise, whatever it holds (size, nesting, types, non-finite numbers)."""
    if len(data) > max_payload(kind):
        raise BadMessage(kind, "oversized", f"{len(data)} bytes")
    try:
        msg = _decoders[kind].decode(data)
    except msgspec.ValidationError as exc:
        # JSON has no NaN/inf; a number that overflows float (1e999) is how one arrives
        raise BadMessage(kind, "non_finite" if "out of range" in str(exc) else "wrong_schema", str(exc)) from None
    except msgspec.DecodeError as exc:
        raise BadMessage(kind, "undecodable", str(exc)) from None
    except RecursionError:
        raise BadMessage(kind, "too_deep", "nested beyond the decoder's limit") from None
    if kind == "events" and not _depth(msg.detail, MAX_DETAIL_DEPTH):
        raise BadMessage(kind, "too_deep", f"detail nested deeper than {MAX_DETAIL_DEPTH}")
    return msg


def decode_all(kind: str, payloads: list[bytes]) -> tuple[list[msgspec.Struct], int]:
    """Decode many payloads of one kind: (the messages that decode, in order; how many did not)."""
    if kind != "events" and payloads and max(map(len, payloads)) <= max_payload(kind):
        dec = _decoders[kind].decode
        try:  # the common case, a whole file of good messages, in one pass
            return [dec(p) for p in payloads], 0
        except (msgspec.DecodeError, msgspec.ValidationError, RecursionError):
            pass
    out = []
    for p in payloads:
        try:
            out.append(decode(kind, p))
        except BadMessage:
            pass
    return out, len(payloads) - len(out)


def json_schema(kind: str) -> dict:
    """The message's JSON Schema with the struct hoisted to the top level (as MCAP tools expect)."""
    schema = msgspec.json.schema(MESSAGE_TYPES[kind])
    defs = schema.pop("$defs", {})
    ref = schema.get("$ref")
    if ref:
        top = dict(defs.pop(ref.split("/")[-1]))
        if defs:
            top["$defs"] = defs
        schema = top
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    return schema


class Keys:
    """Key expressions of one run (docs/architecture.md)."""

    def __init__(self, run: str):
        self.root = f"fleet/{run}"

    def state(self, ship: int) -> str:
        return f"{self.root}/ship/{ship}/state"

    def cmd(self, ship: int) -> str:
        return f"{self.root}/ship/{ship}/cmd"

    def guidance(self, ship: int) -> str:
        return f"{self.root}/ship/{ship}/guidance"

    @property
    def leader(self) -> str:
        return f"{self.root}/leader"

    def feedback(self, ship: int) -> str:
        return f"{self.root}/ship/{ship}/feedback"

    def ship_events(self, ship: int) -> str:
        """What a vessel says happened to it (its leader lost, late, back): on its own key, which
        only it may publish on."""
        return f"{self.root}/ship/{ship}/events"

    @property
    def clock(self) -> str:
        return f"{self.root}/clock"

    @property
    def events(self) -> str:
        return f"{self.root}/events"

    @property
    def stats(self) -> str:
        return f"{self.root}/stats"

    @property
    def leader_events(self) -> str:
        """What the formation leader says happened (its start, rebuild, membership; its counts): on
        its own key, which only it may publish on, so that it cannot speak for the run."""
        return f"{self.root}/leader/events"

    @property
    def scenario(self) -> str:
        return f"{self.root}/scenario"

    def alive(self, role: str, ident: int | str) -> str:
        return f"{self.root}/alive/{role}/{ident}"

    @property
    def all(self) -> str:
        return f"{self.root}/**"


def kind_of_key(key: str) -> str | None:
    """'fleet/run/ship/3/cmd' -> 'cmd'; 'fleet/run/clock' -> 'clock'; unknown -> None."""
    last = key.rsplit("/", 1)[-1]
    return last if last in MESSAGE_TYPES else None


def ship_of_key(key: str) -> int | None:
    parts = key.split("/")
    if len(parts) >= 5 and parts[2] == "ship":
        try:
            return int(parts[3])
        except ValueError:
            return None
    return None
