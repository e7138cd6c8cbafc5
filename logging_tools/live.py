"""Live view: the ships on the map and their formation errors, streamed to Rerun while a run goes.

Fed with state samples as they arrive (from the launcher's hub session); throttled to a few frames
per simulated second so it never slows the fleet. Uses the same map layout as the replay.
"""

from __future__ import annotations

import threading

import msgspec
import numpy as np

from fleet import messages as m
from fleet.metrics import formation_error
from fleet.scenario import Scenario
from logging_tools.replay import blueprint, colour, hull_world, to_map

LIVE_RATE_HZ = 5.0


class LiveView:
    def __init__(self, rec, sc: Scenario):
        import rerun as rr

        self.rr, self.rec, self.sc = rr, rec, sc
        self.every = max(1, int(round(1.0 / (LIVE_RATE_HZ * sc.timing.dt))))
        self.lock = threading.Lock()
        self.leader = [float(sc.leader.varpi0)]  # varpi_1 by step, grown as the run goes
        self.ctl = sc.controller_of(sc.ship_ids[0])
        path = sc.build_path()
        w = np.linspace(sc.leader.varpi0 - 20, sc.leader.varpi0 + sc.leader.speed * sc.timing.duration * 1.5 + 20, 2000)
        j = path.jet(w)
        rec.log("/map/path", rr.LineStrips2D([to_map(j.x, j.y)], colors=[(150, 150, 150)], radii=0.05), static=True)
        for i, sid in enumerate(sc.ship_ids):
            rec.log(f"/errors/formation/ship{sid}", rr.SeriesLines(colors=[colour(i)], names=[f"ship{sid}"]),
                    static=True)

    def _leader_at(self, step: int) -> np.ndarray:
        from fleet.law import leader_step

        while len(self.leader) <= step:
            self.leader.append(leader_step(self.ctl, self.leader[-1]))
        return np.asarray(self.leader)

    def on_state(self, data: bytes) -> None:
        try:
            st = m.decode("state", data)
        except (msgspec.DecodeError, msgspec.ValidationError):
            return
        if st.step % self.every or st.ship not in self.sc.ship_ids:
            return
        rr = self.rr
        with self.lock:
            leader = self._leader_at(st.step)
            i = self.sc.ship_ids.index(st.ship)
            eta = np.array([st.eta])
            err = formation_error(self.sc, st.ship, np.array([st.step]), eta, leader)[0]
            self.rec.set_time("sim_time", duration=st.t)
            self.rec.set_time("step", sequence=st.step)
            self.rec.log(f"/map/ship{st.ship}/hull", rr.LineStrips2D(hull_world(eta), colors=[colour(i)]))
            self.rec.log(f"/map/ship{st.ship}/position", rr.Points2D(to_map(eta[:, 0], eta[:, 1]), colors=[colour(i)],
                                                                     radii=0.08))
            self.rec.log(f"/errors/formation/ship{st.ship}", rr.Scalars(err))


def start_live_view(sc: Scenario, run: str, save: str | None = None):
    """A LiveView on a spawned viewer (or, for tests and headless machines, an .rrd file).
    Returns None, with the reason printed, when no viewer can be started."""
    import os
    import sys

    import rerun as rr

    rec = rr.RecordingStream("fleetsim", recording_id=f"{run}-live")
    if save:
        rec.save(save, default_blueprint=blueprint())
    else:
        if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
            print("live view: no display here; replay the run afterwards with `fleet replay`", file=sys.stderr)
            return None
        try:
            rec.spawn(default_blueprint=blueprint())
        except Exception as exc:  # noqa: BLE001 - the viewer binary may be missing
            print(f"live view: could not start the Rerun viewer ({exc}); continuing without it", file=sys.stderr)
            return None
    return LiveView(rec, sc)
