"""Zenoh session helpers over two in-process peers on 127.0.0.1, multicast scouting off."""

from __future__ import annotations

import dataclasses
import json
import threading
import time

import msgpack
import numpy as np
import pytest
import zenoh

from sparc_stream import keys, session, wire
from sparc_stream.config import ConfigError
from sparc_stream.session import TOPICS, ZenohConfig, open_session
from sparc_stream.telemetry import Metrics

ROBOT = "robot0"


def local(mode: str = "peer", **kw) -> ZenohConfig:
    return ZenohConfig(mode=mode, multicast_scouting=False, gossip_scouting=False,
                       scouting_delay_ms=0, **kw)


@pytest.fixture
def peers():
    ep = session.loopback()
    with open_session(local(listen=(ep,))) as a, open_session(local(connect=(ep,))) as b:
        yield a, b


def wait_for(cond, timeout: float = 3.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.005)
    return cond()


class Inbox:
    """Collects what a decoding subscriber hands over, from Zenoh's thread."""

    def __init__(self) -> None:
        self.items: list[tuple[wire.Message, keys.Key]] = []
        self._lock = threading.Lock()

    def __call__(self, msg, key) -> None:
        with self._lock:
            self.items.append((msg, key))

    def __len__(self) -> int:
        with self._lock:
            return len(self.items)


def messages() -> dict[str, tuple[str, wire.Message]]:
    """One valid message per topic kind, with the key it travels on."""
    state = np.zeros(9, np.float32)
    return {
        "raw": (keys.raw(ROBOT, "agentview"), wire.RawFrame(
            robot=ROBOT, camera="agentview", seq=1, capture_ns=5,
            image=np.full((8, 8, 3), 7, np.uint8))),
        "obs": (keys.obs(ROBOT), wire.Obs(
            seq=1, capture_ns=5, robot=ROBOT, task="Lift", instruction="lift", state=state,
            cameras=("agentview",), height=8, width=8)),
        "frame": (keys.frame(ROBOT, "agentview"), wire.Frame(
            codec="jpeg", model="", weights_hash="", height=8, width=8, seq=0, refresh=True,
            depends_on=(), state_checksum=0, payload=b"\xff\xd8", latent_bytes=2, robot=ROBOT,
            camera="agentview")),
        "actions": (keys.actions(ROBOT), wire.Actions(
            robot=ROBOT, obs_seq=1, actions=np.zeros((4, 7), np.float32), timings={},
            server_id="s")),
        "control": (keys.control(ROBOT), wire.Control(
            robot=ROBOT, camera="", kind="refresh", reason="test", last_good_seq=-1)),
        "telemetry": (keys.telemetry(ROBOT), wire.Telemetry(
            source="test", counters={"a": 1}, timings={}, ts=1.0)),
    }


# ------------------------------------------------------------------ configuration


def test_config_without_a_file_is_explicit():
    zcfg = session.build_config(local(listen=("tcp/127.0.0.1:0",)))
    assert json.loads(zcfg.get_json("mode")) == "peer"
    assert json.loads(zcfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(zcfg.get_json("scouting/gossip/enabled")) is False
    assert json.loads(zcfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    assert json.loads(zcfg.get_json("connect/endpoints")) == []
    assert json.loads(zcfg.get_json("scouting/delay")) == 0


def test_flags_override_a_zenoh_config_file(tmp_path):
    f = tmp_path / "router.json5"
    f.write_text('{ mode: "router", listen: { endpoints: ["tcp/127.0.0.1:7999"] },\n'
                 '  scouting: { multicast: { enabled: true } } }\n')
    zcfg = session.build_config(ZenohConfig(zenoh_config=f))
    assert json.loads(zcfg.get_json("mode")) == "router"  # the file's mode, no --mode given
    assert json.loads(zcfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7999"]
    assert json.loads(zcfg.get_json("scouting/multicast/enabled")) is False  # off unless asked
    zcfg = session.build_config(ZenohConfig(zenoh_config=f, mode="client",
                                            connect=("tcp/10.0.0.1:7447",)))
    assert json.loads(zcfg.get_json("mode")) == "client"
    assert json.loads(zcfg.get_json("connect/endpoints")) == ["tcp/10.0.0.1:7447"]


def test_bad_zenoh_configuration_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        session.build_config(ZenohConfig(zenoh_config=tmp_path / "none.json5"))
    bad = tmp_path / "bad.json5"
    bad.write_text('{ mode: "mesh" }')
    with pytest.raises(ConfigError, match="bad zenoh configuration"):
        session.build_config(ZenohConfig(zenoh_config=bad))
    with pytest.raises(ConfigError, match="not <protocol>/<address>"):
        session.build_config(local(connect=("127.0.0.1:7447",)))


def test_opening_errors_say_what_failed():
    ep = session.loopback()
    with open_session(local(listen=(ep,))):
        with pytest.raises(session.SessionError, match="Address already in use"):
            open_session(local(listen=(ep,)))
    with pytest.raises(session.SessionError, match="mode=\"client\""):
        open_session(local(mode="client", connect=(session.loopback(),)))  # no router there


def test_every_topic_kind_has_a_message_and_qos():
    assert set(TOPICS) == set(keys.KINDS) - {"alive"}
    cc, p = zenoh.CongestionControl, zenoh.Priority
    assert TOPICS["frame"].congestion_control == cc.DROP
    assert TOPICS["raw"].congestion_control == cc.DROP
    for kind in ("actions", "control"):
        assert (TOPICS[kind].congestion_control, TOPICS[kind].priority) == (cc.BLOCK, p.REAL_TIME)
    assert (TOPICS["telemetry"].congestion_control, TOPICS["telemetry"].priority) == (
        cc.DROP, p.DATA_LOW)


# ------------------------------------------------------------------ pub/sub


def test_frame_pub_sub(peers):
    a, b = peers
    key, frame = messages()["frame"]
    sent, got = Metrics("a"), Metrics("b")
    inbox = Inbox()
    with session.subscribe(b, keys.all_frames(ROBOT), inbox, got), \
            session.MessagePublisher(a, key, sent) as pub:
        assert wait_for(pub.matching)
        nbytes = pub.put(frame)
        assert wait_for(lambda: len(inbox) == 1)
    (msg, k), = inbox.items
    assert msg == frame and k == keys.Key(ROBOT, "frame", "agentview")
    assert sent.counter("sent_bytes.frame") == nbytes == got.counter("received_bytes.frame")
    assert got.counter("rejected") == 0


def test_publishers_apply_their_topics_qos(peers):
    a, b = peers
    samples: dict[str, zenoh.Sample] = {}
    sub = b.declare_subscriber(keys.robot_all(ROBOT),
                               lambda s: samples.setdefault(keys.parse(str(s.key_expr)).kind, s))
    with sub:
        for key, msg in messages().values():
            with session.MessagePublisher(a, key) as pub:
                assert wait_for(pub.matching)
                pub.put(msg)
        assert wait_for(lambda: len(samples) == len(TOPICS))
    for kind, s in samples.items():
        assert (s.congestion_control, s.priority, s.express) == (
            TOPICS[kind].congestion_control, TOPICS[kind].priority, TOPICS[kind].express), kind


def test_a_publisher_refuses_another_topics_message(peers):
    a, _ = peers
    with session.MessagePublisher(a, keys.actions(ROBOT)) as pub:
        with pytest.raises(TypeError, match="carries Actions or ObsDropped, not Obs"):
            pub.put(messages()["obs"][1])


def _bad_payloads(kind: str, good: wire.Message) -> dict[str, bytes]:
    data = good.to_bytes()
    body = msgpack.unpackb(data, raw=False, ext_hook=msgpack.ExtType)
    other = messages()["control" if kind != "control" else "obs"][1]
    bad = {
        "truncated": data[: len(data) // 2],
        "malformed": b"\xc1garbage",
        "version": msgpack.packb({**body, "v": 99}, use_bin_type=True),
        "oversized": msgpack.packb({**body, "robot" if "robot" in body else "source":
                                    "x" * (wire.MAX_STR + 1)}, use_bin_type=True),
        "wrong_type": other.to_bytes(),
    }
    if "robot" in body:
        bad["key"] = dataclasses.replace(good, robot="robot1").to_bytes()
    return bad


@pytest.mark.parametrize("kind", sorted(TOPICS))
def test_bad_messages_are_rejected_and_counted_and_serving_goes_on(peers, kind):
    a, b = peers
    key, good = messages()[kind]
    metrics, inbox = Metrics("b"), Inbox()
    bad = _bad_payloads(kind, good)
    with session.subscribe(b, key, inbox, metrics), session.MessagePublisher(a, key) as pub:
        assert wait_for(pub.matching)
        for payload in bad.values():
            a.put(key, payload)
        pub.put(good)
        ok = wait_for(lambda: len(inbox) == 1 and metrics.counter("rejected") == len(bad))
        assert ok, (len(inbox), metrics.counters())
    assert inbox.items[0][0] == good
    for reason in bad:
        assert metrics.counter(f"rejected.{kind}.{reason}") == 1, reason


def test_non_sparc_keys_are_rejected(peers):
    a, b = peers
    metrics, inbox = Metrics("b"), Inbox()
    with session.subscribe(b, "sparc/**", inbox, metrics):
        # a liveliness key carries no messages
        for key in ("sparc/robot0/bogus", "sparc/robot0/alive/server"):
            with a.declare_publisher(key) as pub:
                assert wait_for(lambda: pub.matching_status.matching)
                pub.put(b"x")
        assert wait_for(lambda: metrics.counter("rejected") == 2)
    assert metrics.counter("rejected.unknown.key") == 1
    assert metrics.counter("rejected.alive.key") == 1
    assert len(inbox) == 0


# ------------------------------------------------------------------ shared memory


def test_raw_frames_travel_in_shared_memory(peers):
    a, b = peers
    key, raw = messages()["raw"]
    shm_flags, inbox, metrics = [], Inbox(), Metrics("b")
    plain = b.declare_subscriber(key, lambda s: shm_flags.append(s.payload.as_shm() is not None))
    with plain, session.subscribe(b, key, inbox, metrics), \
            session.raw_publisher(a, ROBOT, "agentview", Metrics("a"),
                                  frame_bytes=len(raw.to_bytes())) as pub:
        assert wait_for(pub.matching)
        for _ in range(3):
            pub.put(raw)
        assert wait_for(lambda: len(inbox) == 3 and len(shm_flags) == 3)
    assert shm_flags == [True, True, True]
    assert all(m == raw for m, _ in inbox.items)


def test_a_full_shared_memory_pool_falls_back_to_a_copy(peers):
    a, b = peers
    key, raw = messages()["raw"]
    raw = dataclasses.replace(raw, image=np.zeros((64, 64, 3), np.uint8))  # 12 KB
    sent, inbox = Metrics("a"), Inbox()
    with session.subscribe(b, key, inbox, Metrics("b")), \
            session.MessagePublisher(a, key, sent, shm_bytes=4096) as pub:  # under one frame
        assert wait_for(pub.matching)
        pub.put(raw)
        assert wait_for(lambda: len(inbox) == 1)
    assert sent.counter("shm_fallback.raw") == 1
    assert inbox.items[0][0] == raw


# ------------------------------------------------------------------ liveliness


def test_liveliness_token_seen_and_lost(peers):
    a, b = peers
    events: list[tuple[keys.Key, bool]] = []
    server = keys.Key(ROBOT, "alive", "server")
    with session.watch_alive(b, keys.all_liveliness(ROBOT), lambda k, up: events.append((k, up))):
        token = session.declare_alive(a, ROBOT, "server")
        assert wait_for(lambda: events == [(server, True)])
        assert session.alive_now(b, keys.all_liveliness(ROBOT)) == [server]
        token.undeclare()
        assert wait_for(lambda: events == [(server, True), (server, False)])
        assert session.alive_now(b, keys.all_liveliness(ROBOT)) == []


def test_liveliness_lost_when_a_process_session_ends(peers):
    a, b = peers
    events: list[tuple[keys.Key, bool]] = []
    edge = keys.Key(ROBOT, "alive", "edge")
    ep = session.loopback()
    on_change = lambda k, up: events.append((k, up))  # noqa: E731
    with open_session(local(listen=(ep,))) as hub, \
            session.watch_alive(hub, keys.all_liveliness("*"), on_change):
        c = open_session(local(connect=(ep,)))
        token = session.declare_alive(c, ROBOT, "edge")  # noqa: F841  (dropped = undeclared)
        assert wait_for(lambda: events == [(edge, True)])
        time.sleep(0.05)
        assert events == [(edge, True)]
        c.close()  # as when the edge process dies: its token goes with its session
        assert wait_for(lambda: events == [(edge, True), (edge, False)])


def test_history_reports_tokens_declared_before_the_watch(peers):
    a, b = peers
    with session.declare_alive(a, ROBOT, "sim"):
        assert wait_for(lambda: session.alive_now(b, keys.all_liveliness(ROBOT), timeout=0.5) != [])
        events: list = []
        with session.watch_alive(b, keys.all_liveliness(ROBOT), lambda k, up: events.append(up)):
            assert wait_for(lambda: events == [True])


def test_loopback_ports_lie_below_the_ephemeral_range():
    """A listener on a port from the ephemeral range can lose it to another session's
    outgoing connection before it binds (seen in CI as "address already in use")."""
    lo = session._ephemeral_ports()[0]
    for _ in range(20):
        port = int(session.loopback().rsplit(":", 1)[1])
        assert 10000 <= port < lo
    assert session.loopback(7447) == "tcp/127.0.0.1:7447"
