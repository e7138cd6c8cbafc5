"""A publish that meets a closing session (a callback still answering when a node's session closes at
the end of a run) is skipped and counted, never an uncaught `zenoh.ZError: session closed`; with
real Zenoh sessions."""

from __future__ import annotations

import threading

import pytest
import zenoh

from launch.zsession import free_port, make_config, publisher


@pytest.mark.timeout(60)
def test_answers_in_a_callback_while_the_session_closes_are_skipped_not_raised():
    port = free_port()
    hub = zenoh.open(make_config("router", listen=[f"tcp/127.0.0.1:{port}"]))
    node = zenoh.open(make_config("client", connect=[f"tcp/127.0.0.1:{port}"]))
    other = zenoh.open(make_config("client", connect=[f"tcp/127.0.0.1:{port}"]))
    try:
        answer = publisher(node, "test/answer")
        errors: list[BaseException] = []
        sent = {"ok": 0, "skipped": 0}
        answering = threading.Event()

        def on_state(_sample: zenoh.Sample) -> None:  # as a vessel answers a state, in the callback
            answering.set()
            try:
                for _ in range(200):
                    sent["ok" if answer.put(b"x" * 64) else "skipped"] += 1
            except BaseException as exc:  # noqa: BLE001 - what the test looks for
                errors.append(exc)

        sub = node.declare_subscriber("test/state", on_state)
        heard = []
        ear = other.declare_subscriber("test/answer", lambda s: heard.append(1))
        state = other.declare_publisher("test/state")
        stop = threading.Event()

        def send_states() -> None:
            while not stop.is_set():
                state.put(b"s")

        t = threading.Thread(target=send_states, daemon=True)
        t.start()
        assert answering.wait(30), "the node never heard a state"
        node.close()  # the end of the run, with answers under way
        stop.set()
        t.join(10)
        assert not errors, errors
        assert answer.skipped_at_close == sent["skipped"] >= 1, sent  # skipped, each counted
        assert not answer.put(b"late")  # and after the close, every put is skipped
        del sub, ear
    finally:
        for s in (other, node, hub):
            if not s.is_closed():
                s.close()


@pytest.mark.timeout(60)
def test_a_put_on_an_open_session_still_raises_its_own_errors():
    """Only a closed session's error is swallowed: a payload Zenoh refuses is raised as before."""
    s = zenoh.open(make_config("peer", listen=["tcp/127.0.0.1:0"]))
    try:
        pub = publisher(s, "test/x")
        with pytest.raises(TypeError):
            pub.put(object())
        assert pub.put(b"fine") and pub.skipped_at_close == 0
    finally:
        s.close()
