"""Which key carries which message, and which member may send it: the one rule every reader of a
run's traffic applies (the recorder's index, `read_run` and so the report, the replay and the
figure, the live view), and the one the hub's access control grants from (launch/security.py).

A message is recognized only on its exact key, relative to the run's root, and only as the kind
that key carries; anything else (`ship/1/x/state`, `ship/1/leader`, `ship/1/stats`, `ship/01/cmd`)
is no message of the run, however its last segment reads:

| key (under fleet/<run>/)  | kind      | sender                                     |
|---------------------------|-----------|--------------------------------------------|
| `ship/<i>/state`          | state     | the plant                                  |
| `ship/<i>/cmd`            | cmd       | vessel i                                   |
| `ship/<i>/guidance`       | guidance  | vessel i                                   |
| `ship/<i>/feedback`       | feedback  | vessel i                                   |
| `ship/<i>/events`         | events    | vessel i: only VESSEL_EVENT_KINDS, about ship i |
| `clock`, `stats`          | clock, stats | the plant                               |
| `events`                  | events    | the plant and the launcher: the run's own kinds only |
| `leader`                  | leader    | the formation leader (path following only) |
| `leader/events`           | events    | the formation leader: only LEADER_EVENT_KINDS and its own counts |

`<i>` is a ship id written as `str(int)` does (no sign, no leading zero). The hub's access control
gives each member exactly the keys this table names for it, so a message recorded on a key is one
its sender was allowed to send there; a reader still refuses a message whose content does not fit
its key (a vessel's event about another ship, a run-level kind on a vessel's or the leader's key).

Files written before the leader had its own events key (their metadata has no LEADER_EVENTS_META)
hold the leader's events on the run's `events` key: a reader of such a file takes them there, by
kind, as the file was written (`event_belongs(..., legacy=True)`); in every newer file and on the
bus a leader's kind on the run's key is no event of the run.
"""

from __future__ import annotations

import threading
from typing import NamedTuple

from fleet.messages import NODE_COUNTS  # a node's own counts as it leaves: a vessel's on its ship's key

SHIP_KINDS = ("state", "cmd", "guidance", "feedback", "events")  # keys under ship/<i>/
VESSEL_KINDS = ("cmd", "guidance", "feedback", "events")  # what vessel i publishes, each on ship/<i>/<kind>
RUN_KINDS = ("clock", "stats", "events", "leader")  # keys right under the run's root
# what a vessel may say about its own ship on ship/<i>/events (its link to the formation leader, its
# plug-in controller failing);
# every other event kind (run_started, run_ended, member_lost, fault_applied, ...) is the run's, and
# counts only from the run's `events` key
VESSEL_EVENT_KINDS = frozenset({"leader_lost", "leader_late", "leader_back", "controller_failed"})
# what the formation leader may say, on leader/events (fleet.leader_machine, fleet.leader): its start,
# its rebuild after a restart or a thaw, its membership; and its own counts as it leaves (NODE_COUNTS,
# node "leader"). None of these is the run's: run_ended and the others count only from `events`.
LEADER_EVENT_KINDS = frozenset({"leader_started", "leader_rebuilt", "leader_left_behind",
                                "leader_member_included", "leader_member_dropped"})
LEADER_EVENTS = "leader/events"  # the leader's events key, relative to the run's root
# the metadata field (in the file's `fleetsim` record) of every file written since the leader's
# events have their own key; its value is that key. A file without it is read by the older rule.
LEADER_EVENTS_META = "leader_events_key"



class Topic(NamedTuple):
    """What a key of the run carries: the message kind, its ship (None for a run-level key) and who
    may send it ("plant", "vessel", "leader", or "run" for the run's events key)."""

    kind: str
    ship: int | None
    sender: str


_SENDER = {"state": "plant", "clock": "plant", "stats": "plant", "events": "run", "leader": "leader"}


def ship_id(text: str) -> int | None:
    """A ship id as keys write it ('3'), else None ('03', '+3', '-1', '3.0', '')."""
    return int(text) if text.isascii() and text.isdigit() and str(int(text)) == text else None


def classify_relative(rel: str) -> Topic | None:
    """The Topic of a key relative to the run's root ('ship/1/cmd', 'clock'), or None."""
    if rel == LEADER_EVENTS:
        return Topic("events", None, "leader")
    parts = rel.split("/")
    if len(parts) == 1:
        return Topic(parts[0], None, _SENDER[parts[0]]) if parts[0] in RUN_KINDS else None
    if len(parts) == 3 and parts[0] == "ship" and parts[2] in SHIP_KINDS:
        sid = ship_id(parts[1])
        if sid is None:
            return None
        return Topic(parts[2], sid, "plant" if parts[2] == "state" else "vessel")
    return None


def classify(key: str, root: str) -> Topic | None:
    """The Topic of a whole key ('fleet/<run>/ship/1/cmd') of the run whose root is `root`
    ('fleet/<run>'), or None for a key outside the run or of no message kind."""
    prefix = root + "/"
    return classify_relative(key[len(prefix):]) if key.startswith(prefix) else None


def classify_key(key: str) -> Topic | None:
    """The Topic of a whole key of whatever run ('fleet/<run>/ship/1/cmd'; a run's name is one
    segment), for a subscriber that hears one run's keys only."""
    parts = key.split("/", 2)
    return classify_relative(parts[2]) if len(parts) == 3 and parts[0] == "fleet" and parts[1] else None


def _counts_of(kind: str, detail: object) -> str | None:
    """The node whose own counts an event is (NODE_COUNTS), else None."""
    node = detail.get("node") if kind == NODE_COUNTS and isinstance(detail, dict) else None
    return node if isinstance(node, str) else None


def leader_event(kind: str, detail: object = None) -> bool:
    """An event only the formation leader says: one of LEADER_EVENT_KINDS, or its own counts."""
    return kind in LEADER_EVENT_KINDS or _counts_of(kind, detail) == "leader"


def event_belongs(topic: Topic, kind: str, ship: int | None, detail: object = None, legacy: bool = False) -> bool:
    """Whether an event of `kind` about `ship` may be believed from the key `topic` came on: the
    run's own kinds only from the run's events key, the leader's only from its own key, a vessel's
    only about its own ship, and a vessel process's own counts only under its own name (`vessel-1`,
    `vessel-2-3`). `legacy`: a file written before the leader had its own key (see the module's
    doc), whose run events key also holds the leader's events."""
    if topic.kind != "events":
        return False
    if topic.sender == "leader":
        return leader_event(kind, detail)
    if topic.ship is None:
        return kind not in VESSEL_EVENT_KINDS and (legacy or not leader_event(kind, detail))
    if ship != topic.ship:
        return False
    if kind == NODE_COUNTS:
        node = _counts_of(kind, detail)
        return node is not None and node.startswith("vessel-") and str(ship) in node.split("-")[1:]
    return kind in VESSEL_EVENT_KINDS


def vessel_keys(root: str, ship: int) -> list[str]:
    """Every key vessel `ship` may put on: exactly these, no wildcard."""
    return [f"{root}/ship/{ship}/{k}" for k in VESSEL_KINDS]


def leader_keys(root: str) -> list[str]:
    """Every key the formation leader may put on: exactly these, no wildcard."""
    return [f"{root}/leader", f"{root}/{LEADER_EVENTS}"]


KEY_BURST = 256  # messages a key may carry ahead of its one per step (a thawed member's backlog)


class KeyBudget:
    """One message per key per step, taken before any decoding: a token bucket per key, refilled by
    one at every step and holding at most KEY_BURST (a member that slept, frozen, may answer the
    states it slept over at once). A member flooding its own key spends its own budget alone; what is
    over it is dropped unread and counted. The plant keeps one over the command keys, the recorder
    over every vessel key. `admit` is called from a subscriber's thread, `step` from the loop that
    sees the steps go by: a lock keeps the count exact."""

    def __init__(self, keys: object, burst: int = KEY_BURST):
        self.burst = burst
        self.tokens = dict.fromkeys(keys, burst)
        self.other = burst  # one shared bucket for keys of no ship of the run (no vessel may put there)
        self.dropped = 0
        self.steps = 0  # step() calls so far: which step a refusal belongs to
        self.over: set[str] = set()  # the keys refused since the last step()
        self._lock = threading.Lock()

    def admit(self, key: str) -> bool:
        return self.judge(key) is None

    def judge(self, key: str) -> int | None:
        """None: admitted. Else refused (counted): the step count it was refused at, negated if the key
        had been refused before in that step, so that a caller can tell a key's first refusal of a
        step (`first_refusal`) without a second look."""
        with self._lock:
            n = self.tokens.get(key)
            if n is None:
                if self.other > 0:
                    self.other -= 1
                    return None
            elif n > 0:
                self.tokens[key] = n - 1
                return None
            self.dropped += 1
            if key in self.over:
                return -self.steps - 1
            self.over.add(key)
            return self.steps

    def step(self) -> None:
        with self._lock:
            self.steps += 1
            self.over.clear()
            b = self.burst
            for k, n in self.tokens.items():
                if n < b:
                    self.tokens[k] = n + 1
            self.other = min(b, self.other + 1)
