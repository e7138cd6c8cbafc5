"""Live view: the replay's layout, streamed to Rerun while a run goes.

Fed with the fleet's messages as they arrive (`on_sample(key, payload)`), throttled to
LIVE_RATE_HZ rows per simulated second. It decodes every sample in the launcher's process, which
costs the fleet some speed (the README gives the figure). Every layer
is computed by the replay's own functions (`logging_tools.replay`) on the rows that arrived and sent
with the replay's `send_layers`, in blocks at most FLUSH_S wall seconds old; the entity layout,
colours and blueprint are the replay's. What the live data cannot give: the whole-run track (static,
drawn by the replay only; the trail is here) and the path's extent (estimated from the scenario
instead of from where the collaborators went).

Layers and the messages they need: map hull, position, heading, trail, slot, leader, the true b and
the formation error from states; s~, e~, omega~, z_psi, |z_nu|, log10 V, b_hat, collaborator,
mediator and desired velocity from guidance (mediator and arrow also need the state of the same
step; a guidance row that comes first waits for it); the applied tau over step k from state k + 1's
`tau_applied`, as the replay draws it (`replay.recorded_thrust`); the text log and the
markers from events (a marker waits for its ship's next state, which places it on the curve). A
series breaks (a `Clear`) where a ship's drawn rows skip one: its source was lost. `subscribe(session,
run)` declares the subscribers for all of them on a Zenoh session (the launcher's hub session).
`close()` waits a moment for the run's last rows, which the subscribers' threads may still be
taking in, then sends everything.

The view never holds the run up: a viewer that goes away (closed, killed) or stops taking rows
within SEND_WAIT_S turns the view off with one line (`off`), and nothing is sent after; the end of
a run waits at most SEND_WAIT_S for delivery and for the stream to close.
"""

from __future__ import annotations

import math
import os
import sys
import threading
from collections import deque
from collections.abc import Callable
from types import ModuleType
from typing import TYPE_CHECKING

import msgspec
import numpy as np

from fleet import messages as m
from fleet import topics
from fleet.law import leader_step
from fleet.scenario import Scenario
from logging_tools.mcap_io import guidance_arrays
from logging_tools.replay import (
    APP_ID,
    SEA_MEAN_S,
    TRAIL_POINTS,
    TRAIL_S,
    Layer,
    blueprint,
    break_layers,
    colour,
    current_layers,
    event_layers,
    formation_layers,
    guidance_entities,
    guidance_map_layers,
    guidance_series_layers,
    leader_layer,
    log_event_styles,
    log_map_frame,
    log_path,
    log_properties,
    log_sea_styles,
    log_ship_styles,
    log_true_b_style,
    map_layers,
    merge_layers,
    runs_underactuated,
    sea_force_layers,
    send_layers,
    thrust_layers,
    true_b_layers,
    true_disturbance,
)
from logging_tools.viewer import LOOPBACK, VIEWER_WAIT_S, ViewerFailed, start_viewer

if TYPE_CHECKING:
    from rerun import RecordingStream

LIVE_RATE_HZ = 5.0
FLUSH_S = 0.25  # wall seconds: rows are sent in blocks, none held longer than this
LIVE_KINDS = ("state", "guidance", "events")
SEND_WAIT_S = 5.0  # wall seconds a block, or the run's last rows, may take to reach a viewer (one gone: not for ever)
QUIET_SDK_LOG = "warn,re_grpc_client=off,re_sdk=off"  # RUST_LOG while rerun is imported (`import_rerun_quietly`)


def import_rerun_quietly() -> ModuleType:
    """The rerun module, its SDK's own log lines about a lost connection silenced (the view says that
    in one line of its own, `LiveView.off`). Rust's logging reads RUST_LOG once, when rerun is first
    imported; it is set for that moment only, so the fleet's nodes started later keep theirs."""
    if "rerun" in sys.modules:
        return sys.modules["rerun"]
    before = os.environ.get("RUST_LOG")
    if before is None:
        os.environ["RUST_LOG"] = QUIET_SDK_LOG
    try:
        import rerun as rr
    finally:
        if before is None:
            os.environ.pop("RUST_LOG", None)
    return rr


def _within(fn: Callable[[], object], timeout_s: float) -> bool:
    """Run fn on a thread of its own; False if it has not returned within timeout_s (it is left to
    finish by itself, a daemon that cannot hold the process)."""
    t = threading.Thread(target=fn, name="live-view-close", daemon=True)
    t.start()
    t.join(timeout_s)
    return not t.is_alive()


class LiveView:
    def __init__(self, rec: RecordingStream, sc: Scenario, run: str = "live", engine: str | None = None,
                 replay_hint: str = "`fleet replay RUN --spawn`"):
        rr = import_rerun_quietly()
        self.rr, self.stream, self.sc = rr, rec, sc
        self.replay_hint = replay_hint
        self.failed: str | None = None  # why the view is off, once it is (`off`)
        self._off_lock = threading.Lock()
        dt = sc.timing.dt
        self.every = max(1, int(round(1.0 / (LIVE_RATE_HZ * dt))))
        self.gap = max(1, int(round(TRAIL_S / TRAIL_POINTS / dt)))
        # states kept for trails, mediators and arrows: only the steps those can ask for
        self.keep = math.gcd(self.every, self.gap)
        keep_n = self.gap * TRAIL_POINTS // self.keep + 2 * self.every // self.keep + 2
        self.lock = threading.Lock()
        self.arrived = threading.Condition(self.lock)  # notified as messages are taken in
        self.path = sc.build_path()
        self.ctl = sc.controller_of(sc.ship_ids[0])
        self.leader = [float(sc.leader.varpi0)]  # varpi_1 by step, grown as the run goes
        self.leader_logged = -1
        self.index = {sid: i for i, sid in enumerate(sc.ship_ids)}
        self.hist: dict[int, deque] = {sid: deque(maxlen=keep_n) for sid in sc.ship_ids}
        self.waiting: dict[int, list] = {sid: [] for sid in sc.ship_ids}  # guidance rows before their state
        self.last: dict[str, dict[int, int]] = {k: {} for k in ("state", "guidance")}  # newest step seen
        self.prev: dict[int, tuple[int, float]] = {}  # ship -> (step, t) of its newest state: tau_applied's step
        self.events: list[m.Event] = []
        self.drawn: dict[str, dict[int, int]] = {"state": {}, "guidance": {}}  # newest drawn row's step
        self.marks: list[m.Event] = []  # events whose marker waits for its ship's next state
        self.errors: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # ship -> (step, formation error) of the newest
        self.pending: list[Layer] = []  # layers not sent yet
        self.closed = False
        # with a [sea]: each ship's running sums of b_env (the last SEA_MEAN_S of them and the one
        # before: its trailing mean, as the replay takes it), b_env at the drawn steps (for V), and
        # the guidance drawn before its state brought b_env
        self.sea = sc.sea is not None
        self.sea_rows = max(1, round(SEA_MEAN_S / dt))
        self.sea_sums: dict[int, deque] = {sid: deque([(0.0, 0.0, 0.0)], maxlen=self.sea_rows + 1)
                                           for sid in sc.ship_ids}
        self.sea_last: dict[int, int] = {}
        self.sea_seen: dict[int, int] = {sid: 0 for sid in sc.ship_ids}
        self.b_env_at: dict[int, dict[int, tuple]] = {sid: {} for sid in sc.ship_ids}
        self.early: dict[int, list[m.Guidance]] = {sid: [] for sid in sc.ship_ids}
        w0 = sc.leader.varpi0
        w_lo, w_hi = w0 - 20, w0 + sc.leader.speed * sc.timing.duration * 1.5 + 20
        log_path(rec, rr, self.path, w_lo, w_hi)
        jp = self.path.jet(np.linspace(w_lo, w_hi, 500))
        north = np.r_[jp.x, [s.eta0[0] for s in sc.ships]]
        east = np.r_[jp.y, [s.eta0[1] for s in sc.ships]]
        log_map_frame(rec, rr, (float(north.min()), float(north.max())), (float(east.min()), float(east.max())))
        meta = {"mode": sc.timing.mode} | ({"engine": engine} if engine else {})
        log_properties(rec, rr, meta, sc, run)
        for i, sid in enumerate(sc.ship_ids):
            log_ship_styles(rec, rr, sid, colour(i), sc.controller_kind(sid) == "guided_underactuated")
            if self.sea:
                log_sea_styles(rec, rr, sid, colour(i))
        log_true_b_style(rec, rr)
        log_event_styles(rec, rr)
        self._stop = threading.Event()
        self._flusher = threading.Thread(target=self._flush_loop, name="live-view-flush", daemon=True)
        self._flusher.start()

    # -- sending -----------------------------------------------------------------------------------
    def _flush_loop(self) -> None:
        while not self._stop.wait(FLUSH_S):
            with self.lock:
                self._send_pending()
            self._delivered()  # outside the lock: the subscribers' threads never wait on the viewer

    def _send_pending(self) -> None:
        """Send what arrived as one block per entity (the caller holds the lock)."""
        if self.pending and not self.closed and self.failed is None:
            layers, self.pending = merge_layers(self.pending), []
            try:
                send_layers(self.stream, self.rr, layers)
            except Exception as exc:  # noqa: BLE001 - whatever the SDK raises, the run goes on
                self.off(exc)
        elif self.failed is not None:
            self.pending = []

    def _delivered(self) -> None:
        """Wait (up to SEND_WAIT_S) until what was sent reached the viewer or file; a connection
        severed (the viewer closed or killed) or a viewer that takes no more turns the view off."""
        if self.failed is not None:
            return
        try:
            self.stream.flush(timeout_sec=SEND_WAIT_S)
        except Exception as exc:  # noqa: BLE001 - rerun raises RuntimeError; the run goes on either way
            self.off(exc)

    def off(self, why: BaseException | str) -> None:
        """Stop sending, and say so in one line (once, whichever thread finds out first)."""
        with self._off_lock:
            if self.failed is not None:
                return
            self.failed = str(why).splitlines()[0] if str(why) else type(why).__name__
        print(f"live view off: the Rerun viewer stopped taking the run ({self.failed}); the run goes on and is "
              f"recorded: replay it afterwards with {self.replay_hint}", file=sys.stderr, flush=True)

    def _emit(self, layers: list[Layer], step: int) -> None:
        self.pending += layers
        if step >= self.sc.steps:  # the run's last rows: do not wait for the next block
            self._send_pending()

    def _complete(self) -> bool:
        """Every ship's last step is in, of every kind this view has been fed."""
        return all(all(last.get(sid, -1) >= self.sc.steps for sid in self.index)
                   for last in self.last.values() if last)

    def flush(self, wait_s: float = 1.0) -> None:
        """Send everything; first wait (up to wait_s) for the run's last rows still on their way (the
        subscribers' threads may lag the run's end)."""
        with self.arrived:
            self.arrived.wait_for(self._complete, timeout=wait_s)
            for sid, early in self.early.items():  # its state never came: V with the scenario's b
                self.early[sid] = []
                for g in early:
                    self._guidance(g, fallback=True)
            for sid, rows in self.waiting.items():  # guidance whose state never came: no mediator
                if rows:
                    self.pending += self._guidance_map(sid, rows)
                    self.waiting[sid] = []
            self._send_pending()
        self._delivered()

    def close(self, wait_s: float = 1.0) -> None:
        """Send everything and close the stream (a viewer's connection or the .rrd file), never
        waiting more than about wait_s + 2 SEND_WAIT_S on a viewer."""
        if self.closed:
            return
        self._stop.set()
        self._flusher.join()
        self.flush(wait_s)
        with self.lock:
            self.closed = True
        if not _within(self.stream.disconnect, SEND_WAIT_S):
            self.off(f"closing the connection took more than {SEND_WAIT_S:g} s")

    # -- taking messages in -------------------------------------------------------------------------
    def _leader_at(self, step: int) -> float:
        while len(self.leader) <= step:
            self.leader.append(leader_step(self.ctl, self.leader[-1]))
        return self.leader[step]

    def _hist_arrays(self, sid: int) -> tuple[np.ndarray, np.ndarray]:
        h = self.hist[sid]
        return np.array([s for s, _ in h], dtype=np.int64), np.array([e for _, e in h], dtype=float).reshape(-1, 3)

    def on_sample(self, key: str, data: bytes) -> None:
        """Any fleet message by its key expression; other keys, and messages of ships not in this run,
        are ignored."""
        tp = topics.classify_key(key)
        kind = tp.kind if tp is not None else None
        take = {"state": self._state, "guidance": self._guidance, "events": self._event}.get(kind)
        if take is None:
            return
        try:
            msg = m.decode(kind, data)
        except m.BadMessage:
            return
        if kind == "events" and not topics.event_belongs(tp, msg.kind, msg.ship, msg.detail):
            return
        if kind != "events" and (msg.ship not in self.index or msg.ship != tp.ship):
            return
        with self.lock:
            take(msg)
            if kind != "events":  # noted as drawn: `flush` waits for every ship's last step
                last = self.last[kind]
                last[msg.ship] = max(last.get(msg.ship, -1), msg.step)
                self.arrived.notify_all()

    def _thrust(self, st: m.ShipState) -> list[Layer]:
        """The thrust held over the step before this state (its `tau_applied`), at the drawn steps; a
        state missing before it leaves a hole, as in the replay."""
        prev = self.prev.get(st.ship)
        if prev is not None and st.step <= prev[0]:  # an older state than one already in
            return []
        self.prev[st.ship] = (st.step, st.t)
        if prev is None or prev[0] != st.step - 1 or prev[0] % self.every:
            return []
        return thrust_layers(st.ship, np.array([prev[0]]), np.array([prev[1]]), np.array([st.tau_applied]))

    def _event(self, e: m.Event) -> None:
        self.events.append(e)
        if e.ship in self.index and e.kind in ("fault", "member_lost", "member_rejoined", "stale", "bad_message"):
            self.marks.append(e)  # its marker goes on the ship's curve at its next state
            log = [ly for ly in event_layers([e], self.sc.timing.dt) if ly.entity == "/events"]
        else:
            log = event_layers([e], self.sc.timing.dt)
        self._emit(log, self.sc.steps if e.kind == "run_ended" else -1)

    def _place_marks(self, st: m.ShipState, w1: float) -> list[Layer]:
        """Markers of this ship's events up to this step, on its formation error at this state."""
        mine = [e for e in self.marks if e.ship == st.ship and (e.step if e.step is not None else -1) <= st.step]
        if not mine:
            return []
        self.marks = [e for e in self.marks if e not in mine]
        err = formation_layers(self.sc, st.ship, np.array([st.step]), np.array([st.t]), np.array([st.eta]),
                               np.array([w1]))[0].fields["scalars"]
        y = {st.ship: (np.array([st.step]), err)}
        return [ly for ly in event_layers(mine, self.sc.timing.dt, y) if ly.entity != "/events"]

    def _breaks(self, kind: str, sid: int, step: int, entities: list[str]) -> list[Layer]:
        """A Clear on the entities if this drawn row comes more than one stride after the last."""
        last = self.drawn[kind].get(sid)
        self.drawn[kind][sid] = step
        if last is None:
            return []
        return break_layers(entities, np.array([last, step]), self.sc.timing.dt, self.every)

    def _sea(self, st: m.ShipState) -> list[Layer]:
        """This state's sea: its b_env into the ship's running sums; at a drawn step the trailing
        mean (once a whole window is in) and the current's arrow, and b_env kept for V."""
        sid = st.ship
        if st.b_env is msgspec.UNSET or st.step <= self.sea_last.get(sid, -1):
            return []
        self.sea_last[sid] = st.step
        c = self.sea_sums[sid]
        last = c[-1]
        c.append((last[0] + st.b_env[0], last[1] + st.b_env[1], last[2] + st.b_env[2]))
        self.sea_seen[sid] += 1
        if st.step % self.every:
            return []
        self.b_env_at[sid][st.step] = st.b_env
        steps, t = np.array([st.step]), np.array([st.t])
        out = current_layers(sid, steps, t, np.array([st.eta]), np.array([st.current]))
        if self.sea_seen[sid] >= self.sea_rows:
            n, lo, hi = self.sea_rows, c[0], c[-1]
            out += sea_force_layers(sid, steps, t, np.array([[(hi[j] - lo[j]) / n for j in range(3)]]))
        return out

    def _state(self, st: m.ShipState) -> None:
        sc, sid = self.sc, st.ship
        layers = self._place_marks(st, self._leader_at(st.step)) if self.marks else []
        layers += self._thrust(st)
        if self.sea:
            layers += self._sea(st)
            early = [g for g in self.early[sid] if g.step <= st.step]
            if early:  # guidance that came before this state: drawn once its b_env is in
                self.early[sid] = [g for g in self.early[sid] if g.step > st.step]
                for g in early:
                    self._guidance(g)
        h = self.hist[sid]
        if st.step % self.keep or (h and st.step <= h[-1][0]):  # every is a multiple of keep
            if layers:
                self._emit(layers, st.step)
            return
        h.append((st.step, st.eta))
        if st.step % self.every:
            if layers:
                self._emit(layers, st.step)
            return
        w1 = np.array([self._leader_at(st.step)])
        steps, t, eta = np.array([st.step]), np.array([st.t]), np.array([st.eta])
        if st.step > self.leader_logged:
            self.leader_logged = st.step
            layers.append(leader_layer(self.path, steps, t, w1))
            layers += true_b_layers(steps, t, true_disturbance(sc, self.events, steps))
        hs, he = self._hist_arrays(sid)
        form = formation_layers(sc, sid, steps, t, eta, w1)
        layers += self._breaks("state", sid, st.step, [ly.entity for ly in form]) + form
        layers += map_layers(sc, self.path, sid, colour(self.index[sid]), steps, t, eta, w1, hs, he, self.gap)
        # guidance rows that came before their state (another subscriber's thread): drawn now
        ready = [gd for gd in self.waiting[sid] if gd["step"][0] <= st.step]
        if ready:
            self.waiting[sid] = [gd for gd in self.waiting[sid] if gd["step"][0] > st.step]
            layers += self._guidance_map(sid, ready)
        self._emit(layers, st.step)

    def _guidance(self, g: m.Guidance, fallback: bool = False) -> None:
        if g.step % self.every:
            return
        sc, sid = self.sc, g.ship
        gd = guidance_arrays([g])
        b_true = true_disturbance(sc, self.events, gd["step"])
        if self.sea and not fallback:  # V with the sea's force at this step, as the replay takes it
            env = self.b_env_at[sid].pop(g.step, None)
            if env is None:
                self.early[sid].append(g)
                return
            b_true = np.array([env], dtype=float)
        layers = self._breaks("guidance", sid, g.step,
                              guidance_entities(sid, sc.controller_kind(sid) == "guided_underactuated"))
        layers += guidance_series_layers(sc, sid, gd, b_true)
        h = self.hist[sid]
        if h and h[-1][0] >= g.step:  # the state of this step is in (the mediator and arrow need it)
            layers += self._guidance_map(sid, [gd])
        else:
            self.waiting[sid].append(gd)
        self._emit(layers, g.step)

    def _guidance_map(self, sid: int, rows: list[dict[str, np.ndarray]]) -> list[Layer]:
        gd = {k: np.concatenate([r[k] for r in rows]) for k in rows[0]}
        hs, he = self._hist_arrays(sid)
        return guidance_map_layers(self.sc, self.path, sid, colour(self.index[sid]), gd, hs, he)


def start_live_view(sc: Scenario, run: str, save: str | None = None, engine: str | None = None, *,
                    replay_hint: str = "`fleet replay RUN --spawn`", wait_s: float = VIEWER_WAIT_S,
                    headless: bool = False, cancel: threading.Event | None = None) -> LiveView | None:
    """A LiveView streaming to a Rerun viewer of its own (`start_viewer`: loopback only, never waited
    for without end, `cancel` stops the wait), or, for tests, into an .rrd file. When no viewer comes
    up, one line says the live view is off and how to see the run afterwards (`replay_hint`), and
    None is returned: the run goes on, its recording is the record."""
    rr = import_rerun_quietly()
    rec = rr.RecordingStream(APP_ID, recording_id=f"{run}-live")
    if save:
        rec.save(save, default_blueprint=blueprint(sc.timing.duration, underactuated=runs_underactuated(sc)))
    else:
        try:
            viewer = start_viewer(None, wait_s, headless, cancel)
        except ViewerFailed as exc:
            print(f"live view off: {exc}; the run goes on and is recorded: replay it afterwards with {replay_hint}",
                  file=sys.stderr)
            return None
        rec.connect_grpc(viewer.url, default_blueprint=blueprint(underactuated=runs_underactuated(sc)))
        print(f"live view: a Rerun viewer (pid {viewer.pid}, listening on {LOOPBACK}:{viewer.port} only)",
              file=sys.stderr)
    return LiveView(rec, sc, f"{run}-live", engine, replay_hint)
