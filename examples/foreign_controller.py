"""A vessel controller that joins a fleetsim run through the wire contract alone: Zenoh and JSON, no
fleetsim import (docs/plugins.md, "A controller in another language"). Any language with a Zenoh
binding does the same five things:

1. open a Zenoh client session to the hub ($FLEET_HUB), with the ship's user and password from the
   JSON file $FLEET_CREDENTIALS names ({"user": "vessel-<i>", "password": ...}) when the run is
   authenticated;
2. subscribe to fleet/<run>/ship/<i>/state (its own ship's states) and fleet/<run>/events (the run's end);
3. wait until a recorder is there (liveliness fleet/<run>/alive/recorder/*), so its first answer is recorded;
4. declare the liveliness token fleet/<run>/alive/vessel/<i>: the plant starts step 0 when every
   member's token is there;
5. answer each state with a command on fleet/<run>/ship/<i>/cmd:
   {"version": 1, "ship": i, "step": <the state's step>, "t": <its t>, "tau": [X, Y, N]}.

`fleet run` starts it for a ship whose scenario entry says `controller = "external"` and
`command = ["python3", "foreign_controller.py"]`; $FLEET_RUN and $FLEET_SHIP say which run and ship.
The law here is examples/pd_controller.py's (plain Python too); the scenario comes from the run's
queryable fleet/<run>/scenario (TOML text).
"""

from __future__ import annotations

import json
import os
import sys
import threading
import tomllib

import zenoh
from pd_controller import SlotPD

VERSION = 1  # the messages' schema version (docs/architecture.md)


def main() -> int:
    hub, run, ship = os.environ["FLEET_HUB"], os.environ["FLEET_RUN"], int(os.environ["FLEET_SHIP"])
    root = f"fleet/{run}"
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([hub]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    creds_file = os.environ.get("FLEET_CREDENTIALS")
    if creds_file:
        with open(creds_file) as f:
            creds = json.load(f)
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(creds["user"]))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(creds["password"]))
    done = threading.Event()
    with zenoh.open(conf) as session:
        scenario_text = None
        while scenario_text is None:
            for reply in session.get(f"{root}/scenario", timeout=2.0):
                if reply.ok is not None:
                    scenario_text = reply.ok.payload.to_bytes().decode()
        scenario = tomllib.loads(scenario_text)
        for s in scenario["ships"]:
            s.setdefault("model", "cybership2")
        scenario["leader"].setdefault("varpi0", 0.0)
        law = SlotPD(ship, scenario)
        steps = round(scenario["timing"]["duration"] / scenario["timing"]["dt"])
        cmd_key = f"{root}/ship/{ship}/cmd"
        lock = threading.Lock()

        def on_state(sample: zenoh.Sample) -> None:
            st = json.loads(sample.payload.to_bytes())
            with lock:
                tau = law.answer(st["step"], st["t"], st["eta"], st["nu"])
            cmd = {"version": VERSION, "ship": ship, "step": st["step"], "t": st["t"], "tau": tau}
            session.put(cmd_key, json.dumps(cmd))

        def on_event(sample: zenoh.Sample) -> None:
            ev = json.loads(sample.payload.to_bytes())
            if ev.get("kind") == "run_ended" and (ev.get("step") or 0) >= steps:
                done.set()

        recorder = threading.Event()

        def on_plant(sample: zenoh.Sample) -> None:  # the plant gone (the launcher stopped or killed): leave
            if sample.kind == zenoh.SampleKind.DELETE:
                done.set()

        def on_recorder(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                recorder.set()

        subs = [session.declare_subscriber(f"{root}/ship/{ship}/state", on_state),
                session.declare_subscriber(f"{root}/events", on_event),
                session.liveliness().declare_subscriber(f"{root}/alive/recorder/*", on_recorder, history=True),
                session.liveliness().declare_subscriber(f"{root}/alive/plant/0", on_plant)]
        recorder.wait(10.0)
        token = session.liveliness().declare_token(f"{root}/alive/vessel/{ship}")
        print(f"foreign controller: ship {ship} of run {run} answering on {cmd_key}", flush=True)
        done.wait()
        del subs, token
    return 0


if __name__ == "__main__":
    sys.exit(main())
