"""`sparc relay` on the real path: transparent without faults, the server's only link, and a
rate-limited uplink that queues and then drops at its bound."""

from __future__ import annotations

import threading
import time

import pytest
from relay_rig import RelayedEndpoints
from stream_fixtures import CAMERAS, Daemon, Robot, edge_heard_server, local, tiny_policy, wait_for

from edge.daemon import main as edge_main
from server.daemon import main as server_main
from sparc_stream import cli, keys, session
from sparc_stream.faults import FaultConfig, RateLimit
from sparc_stream.relay import Relay


def run_through_relay(faults: FaultConfig | None, steps: int, timeout: float):
    ep = RelayedEndpoints()
    with session.open_session(local(listen=(ep.robot,))) as zs, ep.relay(faults) as relay:
        robot = Robot(zs)
        edge = Daemon(edge_main, ep.edge_config("jpeg"))
        server = Daemon(server_main, ep.server_config("jpeg"), policy=tiny_policy())
        try:
            assert wait_for(lambda: robot.alive("edge") and robot.alive("server"))
            assert wait_for(lambda: edge_heard_server(robot))
            answers = [robot.step(seq, timeout=timeout) for seq in range(steps)]
            assert wait_for(lambda: robot.counters("server").get("received.obs", 0) >= steps)
            server_counters = robot.counters("server")
        finally:
            rcs = (server.close(), edge.close())
            robot.close()
        return answers, server_counters, relay.counters(), rcs


def test_without_faults_the_relay_is_transparent():
    answers, server, relay, rcs = run_through_relay(None, steps=5, timeout=10.0)
    assert rcs == (0, 0)
    assert [a.obs_seq for a in answers] == list(range(5))
    assert relay["up.forwarded.frame"] == 5 * len(CAMERAS) and relay["up.forwarded.obs"] == 5
    assert relay["down.forwarded.actions"] == 5
    assert relay["tokens_mirrored.edge"] >= 1 and relay["tokens_mirrored.server"] >= 1
    assert not [k for k in relay if ".dropped." in k or ".held." in k]
    assert server.get("rejected", 0) == 0


def test_the_relay_is_the_servers_only_path():
    faults = FaultConfig(drop=1.0, kinds=("frame",))
    answers, server, relay, rcs = run_through_relay(faults, steps=3, timeout=1.0)
    assert rcs == (0, 0) and answers == [None] * 3
    assert relay["up.dropped.frame"] == 3 * len(CAMERAS) and relay["up.forwarded.obs"] == 3
    assert server["received.obs"] == 3 and server.get("received.frame", 0) == 0


def test_a_rate_limited_uplink_queues_then_drops_at_its_bound_and_the_downlink_is_free():
    # 160 kbit/s = 20 000 bytes/s, 30 000 bytes may wait: ten 10 000-byte frames offered at
    # once leave 0.5 s apart; those beyond the bound (three fit) are dropped, none blocks.
    edge_ep, server_ep = session.loopback(), session.loopback()
    got: list[tuple[float, int]] = []
    lock = threading.Lock()

    def on_frame(sample) -> None:
        with lock:
            got.append((time.monotonic(), len(sample.payload.to_bytes())))

    relay = Relay(local(listen=(edge_ep,)), local(listen=(server_ep,)), robot="r",
                  rates={"up": RateLimit(kbit=160, queue_bytes=30_000)})
    with relay, session.open_session(local(connect=(edge_ep,))) as edge_side, \
            session.open_session(local(connect=(server_ep,))) as server_side:
        sub = server_side.declare_subscriber(keys.all_frames("r"), on_frame)
        actions: list[int] = []
        down_sub = edge_side.declare_subscriber(
            keys.actions("r"), lambda sample: actions.append(len(sample.payload.to_bytes())))
        pub = edge_side.declare_publisher(keys.frame("r", "cam"))
        down = server_side.declare_publisher(keys.actions("r"))
        probes = 0
        while not (got and actions) and probes < 50:  # until every subscription is in place
            pub.put(b"p" * 100)
            down.put(b"q")
            probes += 1
            time.sleep(0.2)
        assert got and actions, "no probe crossed the relay"
        time.sleep(0.1)  # the probes have left the link
        with lock:
            got.clear()
        n_down = relay.counters()["down.forwarded.actions"]
        t0 = time.monotonic()
        for i in range(10):
            pub.put(bytes([i]) * 10_000)
        for _ in range(20):
            down.put(b"a" * 10_000)  # the downlink is not limited
        assert wait_for(lambda: len(got) >= 3, timeout=10)
        time.sleep(0.6)  # nothing more comes
        sub.undeclare()
        down_sub.undeclare()
        c = relay.counters()
    assert [n for _, n in got] == [10_000] * 3
    assert c["up.overflow.frame"] == 7
    assert c["up.bytes.frame"] == 30_000 + 100 * c["up.forwarded.frame"] - 300
    assert c["down.forwarded.actions"] == n_down + 20 and "down.overflow.actions" not in c
    for i, (t, _) in enumerate(got):
        assert t - t0 >= 0.5 * (i + 1) - 0.01, (i, t - t0)
    assert got[-1][0] - t0 < 1.5 + 1.0
    assert relay.stats()["rates"] == {"up": {"kbit": 160, "queue_bytes": 30_000}}


def test_a_message_nobody_on_the_far_side_subscribes_to_never_reaches_the_link():
    # As Zenoh routes: the robot's telemetry crosses only while the server side listens.
    edge_ep, server_ep = session.loopback(), session.loopback()
    frames, telemetry = [], []
    relay = Relay(local(listen=(edge_ep,)), local(listen=(server_ep,)), robot="r",
                  rates={"up": RateLimit(kbit=1000, queue_bytes=100_000)})
    with relay, session.open_session(local(connect=(edge_ep,))) as edge_side, \
            session.open_session(local(connect=(server_ep,))) as server_side:
        sub = server_side.declare_subscriber(keys.all_frames("r"), frames.append)
        frame_pub = edge_side.declare_publisher(keys.frame("r", "cam"))
        tele_pub = edge_side.declare_publisher(keys.telemetry("r"))
        assert wait_for(lambda: frame_pub.put(b"f") or bool(frames), timeout=10)
        for _ in range(5):
            tele_pub.put(b"t" * 500)
        time.sleep(0.5)
        unheard = relay.counters()
        tele_sub = server_side.declare_subscriber(keys.telemetry("r"), telemetry.append)
        assert wait_for(lambda: tele_pub.put(b"t" * 500) or bool(telemetry), timeout=10)
        heard = relay.counters()
        sub.undeclare()
        tele_sub.undeclare()
    assert unheard["up.unsubscribed.telemetry"] >= 5
    assert "up.forwarded.telemetry" not in unheard and "up.bytes.telemetry" not in unheard
    assert heard["up.forwarded.telemetry"] >= 1
    assert unheard["up.forwarded.frame"] >= 1


def test_relay_cli_refuses_bad_options(caplog):
    assert cli.main(["relay", "--edge-connect", "tcp/127.0.0.1:1", "--drop", "2"]) == 2
    assert "drop=2.0 is not a probability" in caplog.text
    assert cli.main(["relay", "--edge-connect", "tcp/127.0.0.1:1"]) == 2
    assert "the server side needs" in caplog.text
    assert cli.main(["relay", "--edge-connect", "tcp/127.0.0.1:1", "--server-listen",
                     "tcp/127.0.0.1:2", "--up-kbit", "-5"]) == 2
    assert "must be a non-negative number" in caplog.text
    with pytest.raises(SystemExit):  # argparse: not one of the choices
        cli.main(["relay", "--fault-directions", "sideways"])
