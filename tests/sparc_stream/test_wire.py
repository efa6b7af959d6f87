"""The wire format: golden bytes, round trips, and a typed rejection for every kind of bad input."""

from __future__ import annotations

import dataclasses

import msgpack
import numpy as np
import pytest

from sparc_stream import wire


def samples() -> dict[str, wire.Message]:
    return {
        "frame": wire.Frame(codec="hyperprior", model="bb-64-96", weights_hash="ab12", height=128,
                            width=128, seq=7, refresh=False, depends_on=(6,),
                            state_checksum=305419896, payload=b"\x00\x01\xfe\xff",
                            latent_bytes=3, robot="robot0", camera="agentview",
                            capture_ns=1_700_000_000_000_000_000, timings={"encode_ms": 4.5},
                            obs_seq=7),
        "obs": wire.Obs(seq=7, capture_ns=1_700_000_000_000_000_000, robot="robot0", task="Lift",
                        instruction="lift the red cube",
                        state=np.array([0.5, -1.0, 2.25], np.float32),
                        cameras=("agentview", "robot0_eye_in_hand"), height=128, width=128,
                        committed=np.arange(14, dtype=np.float32).reshape(2, 7) / 16),
        "raw": wire.RawFrame(robot="robot0", camera="agentview", seq=7, capture_ns=42,
                             image=np.arange(12, dtype=np.uint8).reshape(2, 2, 3)),
        "actions": wire.Actions(robot="robot0", obs_seq=7,
                                actions=np.arange(14, dtype=np.float32).reshape(2, 7) / 8,
                                timings={"policy_ms": 12.5}, server_id="gpu0-1",
                                max_committed=10),
        "control": wire.Control(robot="robot0", camera="agentview", kind="refresh", reason="gap",
                                last_good_seq=5),
        "dropped": wire.ObsDropped(robot="robot0", obs_seq=7, reason="frames_overdue",
                                   server_id="gpu0-1"),
        "telemetry": wire.Telemetry(source="edge:robot0", counters={"frames": 3, "rejected": 0},
                                    timings={"encode_ms.p50": 4.0}, ts=1700000000.25),
    }


# Protocol version 1. A change here is a wire-format change: bump PROTOCOL_VERSION
# on purpose, then regenerate these, never the other way round.
GOLDEN = {
    # Frame.obs_seq was added after the first golden bytes (the map grew from 0x11 to 0x12
    # entries); frames written before it still decode, see test_frame_without_obs_seq.
    "frame": (
        "de0012a17601a174a56672616d65a5636f646563aa68797065727072696f72a56d6f64656ca862622d36342d"
        "3936ac776569676874735f68617368a461623132a6686569676874cc80a57769647468cc80a373657107a772"
        "656672657368c2aa646570656e64735f6f6e9106ae73746174655f636865636b73756dce12345678a7706179"
        "6c6f6164c4040001feffac6c6174656e745f627974657303a5726f626f74a6726f626f7430a663616d657261"
        "a96167656e7476696577aa636170747572655f6e73cf17979cfe362a0000a774696d696e677381a9656e636f"
        "64655f6d73cb4012000000000000a76f62735f73657107"
    ),
    "obs": (
        "8ca17601a174a36f6273a373657107aa636170747572655f6e73cf17979cfe362a0000a5726f626f74a6726f"
        "626f7430a47461736ba44c696674ab696e737472756374696f6eb16c69667420746865207265642063756265"
        "a57374617465c7190193a7666c6f617433329103c40c0000003f000080bf00001040a763616d6572617392a9"
        "6167656e7476696577b2726f626f74305f6579655f696e5f68616e64a6686569676874cc80a57769647468cc"
        "80a9636f6d6d6974746564c7460193a7666c6f61743332920207c438000000000000803d0000003e0000403e"
        "0000803e0000a03e0000c03e0000e03e0000003f0000103f0000203f0000303f0000403f0000503f"
    ),
    "raw": (
        "87a17601a174a3726177a5726f626f74a6726f626f7430a663616d657261a96167656e7476696577a3736571"
        "07aa636170747572655f6e732aa5696d616765c7190193a575696e743893020203c40c000102030405060708"
        "090a0b"
    ),
    "actions": (
        "88a17601a174a7616374696f6e73a5726f626f74a6726f626f7430a76f62735f73657107a7616374696f6e73"
        "c7460193a7666c6f61743332920207c438000000000000003e0000803e0000c03e0000003f0000203f000040"
        "3f0000603f0000803f0000903f0000a03f0000b03f0000c03f0000d03fa774696d696e677381a9706f6c6963"
        "795f6d73cb4029000000000000a97365727665725f6964a6677075302d31ad6d61785f636f6d6d6974746564"
        "0a"
    ),
    "control": (
        "87a17601a174a7636f6e74726f6ca5726f626f74a6726f626f7430a663616d657261a96167656e7476696577"
        "a46b696e64a772656672657368a6726561736f6ea3676170ad6c6173745f676f6f645f73657105"
    ),
    # Added after the first golden bytes; a robot that predates it rejects it by type.
    "dropped": (
        "86a17601a174a764726f70706564a5726f626f74a6726f626f7430a76f62735f73657107a6726561736f6eae66"
        "72616d65735f6f766572647565a97365727665725f6964a6677075302d31"
    ),
    "telemetry": (
        "86a17601a174a974656c656d65747279a6736f75726365ab656467653a726f626f7430a8636f756e74657273"
        "82a66672616d657303a872656a656374656400a774696d696e677381ad656e636f64655f6d732e703530cb40"
        "10000000000000a27473cb41d954fc40100000"
    ),
}

KINDS = sorted(GOLDEN)


def body_of(msg: wire.Message) -> dict:
    """The message's msgpack map, arrays left as raw ext objects, to tamper with."""
    return msgpack.unpackb(msg.to_bytes(), raw=False, ext_hook=msgpack.ExtType)


def packed(body: dict) -> bytes:
    return msgpack.packb(body, use_bin_type=True)


def ext(dtype, shape, raw: bytes) -> msgpack.ExtType:
    return msgpack.ExtType(1, msgpack.packb([dtype, shape, raw], use_bin_type=True))


def test_every_message_type_has_a_golden_sample():
    assert set(GOLDEN) == set(wire.Message._registry) == set(samples())


@pytest.mark.parametrize("kind", KINDS)
def test_golden_bytes(kind):
    msg = samples()[kind]
    assert msg.to_bytes().hex() == GOLDEN[kind]
    assert wire.unpack(bytes.fromhex(GOLDEN[kind])) == msg


@pytest.mark.parametrize("kind", KINDS)
def test_round_trip(kind):
    msg = samples()[kind]
    back = type(msg).from_bytes(msg.to_bytes())
    assert back == msg and type(back) is type(msg)
    for f in dataclasses.fields(msg):
        v = getattr(back, f.name)
        if isinstance(v, np.ndarray):
            ref = getattr(msg, f.name)
            assert v.dtype == ref.dtype and v.shape == ref.shape
            assert not v.flags.writeable  # a read-only view of the received bytes


def test_frame_without_obs_seq_decodes_as_minus_one():
    body = body_of(samples()["frame"])
    del body["obs_seq"]  # a frame written before the field existed (`sparc compress` files)
    assert wire.Frame.from_bytes(packed(body)).obs_seq == -1
    with pytest.raises(wire.FieldError, match="obs_seq -2 is below -1"):
        dataclasses.replace(samples()["frame"], obs_seq=-2)


def test_obs_and_actions_from_before_real_time_chunking_still_decode():
    """Obs.committed and Actions.max_committed came after protocol 1's first bytes: an
    old robot's obs carries no committed actions, an old server's policy takes none."""
    obs = body_of(samples()["obs"])
    del obs["committed"]
    old = wire.Obs.from_bytes(packed(obs))
    assert old.committed.shape == (0, 7) and old.committed.dtype == np.float32
    actions = body_of(samples()["actions"])
    del actions["max_committed"]
    assert wire.Actions.from_bytes(packed(actions)).max_committed == 0
    with pytest.raises(wire.ShapeError, match="7 columns"):
        dataclasses.replace(samples()["obs"], committed=np.zeros((2, 3), np.float32))
    with pytest.raises(wire.FieldError, match="NaN"):
        dataclasses.replace(samples()["obs"], committed=np.full((1, 7), np.nan, np.float32))
    with pytest.raises(wire.FieldError, match="negative"):
        dataclasses.replace(samples()["actions"], max_committed=-1)


def test_equality_sees_array_contents_and_dtype():
    a = samples()["actions"]
    assert a != dataclasses.replace(a, actions=a.actions + 1)
    assert a != dataclasses.replace(a, server_id="other")


def test_big_endian_arrays_arrive_with_their_values():
    values = np.arange(14, dtype=">f4").reshape(2, 7)
    msg = dataclasses.replace(samples()["actions"], actions=values)
    back = wire.Actions.from_bytes(msg.to_bytes())
    assert back.actions.dtype == np.float32
    np.testing.assert_array_equal(back.actions, values.astype(np.float32))


def test_expect_pins_the_type():
    with pytest.raises(wire.WrongMessageType, match="expected a 'actions' message, got 'obs'"):
        wire.Actions.from_bytes(samples()["obs"].to_bytes())


# ------------------------------------------------------------------ truncation, garbage


@pytest.mark.parametrize("kind", KINDS)
def test_every_prefix_is_truncated(kind):
    data = samples()[kind].to_bytes()
    for n in range(len(data)):
        with pytest.raises(wire.TruncatedMessage):
            wire.unpack(data[:n])


def test_trailing_bytes_are_refused():
    with pytest.raises(wire.MalformedMessage, match="trailing"):
        wire.unpack(samples()["control"].to_bytes() + b"\x00")


def test_random_bytes_are_refused():
    rng = np.random.default_rng(0)
    for _ in range(3000):
        data = rng.bytes(int(rng.integers(1, 200)))
        with pytest.raises(wire.WireError):
            wire.unpack(data)


@pytest.mark.parametrize("kind", KINDS)
def test_corrupted_messages_decode_or_raise_wire_errors_only(kind):
    good = samples()[kind].to_bytes()
    rng = np.random.default_rng(1)
    outcomes = set()
    for _ in range(2000):
        data = bytearray(good)
        for i in rng.integers(0, len(data), size=int(rng.integers(1, 4))):
            data[i] = int(rng.integers(0, 256))
        try:
            outcomes.add(type(wire.unpack(bytes(data))).__name__)
        except wire.WireError as e:  # anything else escaping is the bug this test looks for
            outcomes.add(e.reason)
    assert len(outcomes) > 3  # the flips reached more than one check


def test_non_map_messages():
    with pytest.raises(wire.MalformedMessage, match="expected a map"):
        wire.unpack(msgpack.packb([1, "frame"]))
    with pytest.raises(wire.MalformedMessage, match="not a msgpack"):
        wire.unpack(b"\xc1")  # a reserved byte


# ------------------------------------------------------------------ version and type


@pytest.mark.parametrize("version", [0, 2, "1", 1.0, True, None])
def test_wrong_version(version):
    body = body_of(samples()["obs"])
    body["v"] = version
    with pytest.raises(wire.UnknownVersion, match="protocol version"):
        wire.unpack(packed(body))


def test_version_is_checked_before_the_arrays():
    body = body_of(samples()["raw"])
    body["v"] = 2
    body["image"] = msgpack.ExtType(7, b"a future array format")
    with pytest.raises(wire.UnknownVersion):
        wire.unpack(packed(body))


def test_missing_version():
    body = body_of(samples()["obs"])
    del body["v"]
    with pytest.raises(wire.UnknownVersion):
        wire.unpack(packed(body))


@pytest.mark.parametrize("mtype", ["bogus", "", 3, None])
def test_unknown_type(mtype):
    body = body_of(samples()["obs"])
    body["t"] = mtype
    with pytest.raises(wire.UnknownMessageType):
        wire.unpack(packed(body))


# ------------------------------------------------------------------ fields


WRONG = {str: 5, int: "5", float: "5.0", bool: 1, bytes: "text", np.ndarray: [1, 2, 3]}


def _wrong_value(msg, name):
    v = getattr(msg, name)
    for tp, wrong in WRONG.items():
        if type(v) is tp or (tp is np.ndarray and isinstance(v, np.ndarray)):
            return wrong
    return 5 if isinstance(v, (tuple, dict)) else "x"


@pytest.mark.parametrize("kind", KINDS)
def test_wrong_field_types(kind):
    msg = samples()[kind]
    for f in dataclasses.fields(msg):
        body = body_of(msg)
        body[f.name] = _wrong_value(msg, f.name)
        with pytest.raises(wire.FieldError, match=f"{msg.TYPE}.{f.name}"):
            wire.unpack(packed(body))


@pytest.mark.parametrize("kind", KINDS)
def test_missing_and_unknown_fields(kind):
    msg = samples()[kind]
    first = dataclasses.fields(msg)[0].name
    body = body_of(msg)
    del body[first]
    with pytest.raises(wire.FieldError, match="missing fields"):
        wire.unpack(packed(body))
    body = body_of(msg)
    body["extra"] = 1
    with pytest.raises(wire.FieldError, match="unknown fields 'extra'"):
        wire.unpack(packed(body))


def test_wrong_item_types_inside_containers():
    body = body_of(samples()["telemetry"])
    body["counters"] = {"frames": 1.5}
    with pytest.raises(wire.FieldError, match="telemetry.counters"):
        wire.unpack(packed(body))
    body = body_of(samples()["obs"])
    body["cameras"] = ["agentview", 3]
    with pytest.raises(wire.FieldError, match="obs.cameras"):
        wire.unpack(packed(body))


def test_construction_checks_types_too():
    with pytest.raises(wire.FieldError, match="control.last_good_seq"):
        dataclasses.replace(samples()["control"], last_good_seq="5")
    # numpy scalars are accepted and stored as Python numbers
    c = dataclasses.replace(samples()["control"], last_good_seq=np.int64(3))
    assert type(c.last_good_seq) is int


# ------------------------------------------------------------------ sizes


def test_oversized_message():
    with pytest.raises(wire.Oversized):
        wire.unpack(b"\x00" * (wire.MAX_MESSAGE_BYTES + 1))


def test_oversized_string():
    body = body_of(samples()["obs"])
    body["instruction"] = "x" * (wire.MAX_STR + 1)
    with pytest.raises(wire.Oversized, match="obs.instruction"):
        wire.unpack(packed(body))
    body["instruction"] = "x" * (8 * wire.MAX_STR)  # over the decoder's own limit as well
    with pytest.raises(wire.Oversized):
        wire.unpack(packed(body))
    with pytest.raises(wire.Oversized):
        dataclasses.replace(samples()["obs"], task="x" * (wire.MAX_STR + 1))


def test_oversized_list_and_map():
    body = body_of(samples()["frame"])
    body["depends_on"] = list(range(wire.MAX_ITEMS + 1))
    with pytest.raises(wire.Oversized):
        wire.unpack(packed(body))
    body = body_of(samples()["telemetry"])
    body["counters"] = {f"c{i}": i for i in range(wire.MAX_ITEMS + 1)}
    with pytest.raises(wire.Oversized):
        wire.unpack(packed(body))


def test_oversized_array_and_payload():
    side = int(np.ceil(np.sqrt(wire.MAX_ARRAY_BYTES / 3))) + 1
    raw = bytes(side * side * 3)
    assert len(raw) > wire.MAX_ARRAY_BYTES
    body = body_of(samples()["raw"])
    body["image"] = ext("uint8", [side, side, 3], raw)
    with pytest.raises(wire.Oversized):
        wire.unpack(packed(body))
    body = body_of(samples()["frame"])
    body["payload"] = raw
    with pytest.raises(wire.Oversized):
        wire.unpack(packed(body))
    with pytest.raises(wire.Oversized):
        dataclasses.replace(samples()["frame"], payload=raw)


def test_integers_beyond_64_bits_cannot_be_built():
    with pytest.raises(wire.Oversized):
        dataclasses.replace(samples()["obs"], capture_ns=2**64)


# ------------------------------------------------------------------ shapes and dtypes


@pytest.mark.parametrize("actions", [
    np.zeros((2, 6), np.float32),  # 6 columns
    np.zeros((7,), np.float32),  # 1-D
    np.zeros((2, 7), np.float64),  # wrong dtype
    np.zeros((0, 7), np.float32),  # empty chunk
    np.zeros((2, 7, 1), np.float32),
])
def test_action_shapes(actions):
    with pytest.raises(wire.FieldError, match="actions"):
        dataclasses.replace(samples()["actions"], actions=actions)
    body = body_of(samples()["actions"])
    body["actions"] = ext(actions.dtype.name, list(actions.shape), actions.tobytes())
    with pytest.raises(wire.FieldError, match="actions"):
        wire.unpack(packed(body))


def test_actions_must_be_finite():
    bad = np.zeros((2, 7), np.float32)
    bad[1, 3] = np.nan
    with pytest.raises(wire.FieldError, match="NaN"):
        dataclasses.replace(samples()["actions"], actions=bad)


@pytest.mark.parametrize("image", [
    np.zeros((2, 2, 4), np.uint8), np.zeros((2, 2), np.uint8), np.zeros((2, 2, 3), np.float32),
    np.zeros((0, 2, 3), np.uint8),
])
def test_raw_image_shapes(image):
    with pytest.raises(wire.FieldError, match="raw.image"):
        dataclasses.replace(samples()["raw"], image=image)


def test_obs_state_shape():
    with pytest.raises(wire.ShapeError, match="obs.state"):
        dataclasses.replace(samples()["obs"], state=np.zeros((3, 3), np.float32))
    with pytest.raises(wire.FieldError, match="obs.state"):
        dataclasses.replace(samples()["obs"], state=np.array([np.inf], np.float32))


@pytest.mark.parametrize("dtype", ["object", "O", "<U3", "complex128", 5])
def test_disallowed_dtypes_on_decode(dtype):
    body = body_of(samples()["raw"])
    body["image"] = ext(dtype, [2, 2, 3], bytes(12))
    with pytest.raises(wire.ShapeError, match="not allowed"):
        wire.unpack(packed(body))


def test_object_arrays_cannot_be_built():
    with pytest.raises(wire.ShapeError, match="object"):
        dataclasses.replace(samples()["obs"], state=np.array([object()], dtype=object))


@pytest.mark.parametrize("shape,raw", [
    ([2, 2, 3], bytes(11)),  # too few bytes for the shape
    ([2, -2, 3], bytes(12)),
    ([2, True, 3], bytes(6)),
    ("223", bytes(12)),
    ([2**62, 2**62, 3], b""),  # a product that overflows int64
    # empty (a side is 0), but its other sides multiply past numpy's size limit: found by
    # the 100k fuzz run, numpy's reshape raised a bare ValueError
    ([0, 256, 0, 2**56], b""),
])
def test_array_shape_must_match_its_bytes(shape, raw):
    body = body_of(samples()["raw"])
    body["image"] = ext("uint8", shape, raw)
    with pytest.raises(wire.ShapeError):
        wire.unpack(packed(body))


def test_malformed_array_ext():
    body = body_of(samples()["raw"])
    body["image"] = msgpack.ExtType(1, b"\x93\xa5uint8")  # a 3-list cut short
    with pytest.raises(wire.MalformedMessage, match="malformed array"):
        wire.unpack(packed(body))
    body["image"] = msgpack.ExtType(9, b"")
    with pytest.raises(wire.MalformedMessage, match="ext type 9"):
        wire.unpack(packed(body))


def test_bool_arrays_hold_only_zero_and_one():
    body = body_of(samples()["raw"])
    body["image"] = ext("bool", [2, 2, 3], bytes([2] * 12))
    with pytest.raises(wire.ShapeError, match="bool"):
        wire.unpack(packed(body))


# ------------------------------------------------------------------ values


@pytest.mark.parametrize("kind,changes,match", [
    ("frame", {"height": 0}, "image size"),
    ("frame", {"seq": -1}, "negative"),
    ("frame", {"depends_on": (7,)}, "earlier frame"),
    ("frame", {"camera": "a/b"}, "forbidden"),
    ("obs", {"robot": "robot*"}, "forbidden"),
    ("obs", {"robot": ""}, "non-empty"),
    ("obs", {"cameras": ()}, "non-empty"),
    ("obs", {"cameras": ("a", "a")}, "unique"),
    ("obs", {"width": 9000}, "obs.width"),
    ("raw", {"camera": "cam#1"}, "forbidden"),
    ("actions", {"obs_seq": -3}, "negative"),
    ("control", {"kind": "reboot"}, "control.kind"),
    ("dropped", {"reason": "bored"}, "dropped.reason"),
    ("dropped", {"obs_seq": -1}, "negative"),
    ("dropped", {"robot": "robot/1"}, "forbidden"),
    ("control", {"last_good_seq": -2}, "below -1"),
    ("telemetry", {"counters": {"x": -1}}, "negative"),
])
def test_value_checks(kind, changes, match):
    msg = samples()[kind]
    with pytest.raises(wire.FieldError, match=match):
        dataclasses.replace(msg, **changes)
    body = body_of(msg)
    body.update({k: list(v) if isinstance(v, tuple) else v for k, v in changes.items()})
    with pytest.raises(wire.FieldError, match=match):
        wire.unpack(packed(body))


def test_the_actions_topic_takes_chunks_and_drop_notices_and_nothing_else():
    both = (wire.Actions, wire.ObsDropped)
    for kind in ("actions", "dropped"):
        msg = samples()[kind]
        back = wire.unpack(msg.to_bytes(), expect=both)
        assert back == msg and type(back) is type(msg)
    with pytest.raises(wire.WrongMessageType, match="'actions' or 'dropped' message, got 'obs'"):
        wire.unpack(samples()["obs"].to_bytes(), expect=both)
    with pytest.raises(wire.WrongMessageType, match="expected a 'actions' message"):
        wire.unpack(samples()["dropped"].to_bytes(), expect=wire.Actions)


def test_a_build_without_drop_notices_rejects_one_by_its_type(monkeypatch):
    """What a robot that predates ObsDropped does with one: a typed rejection (counted as
    ``rejected.actions.type`` by the subscriber), not a crash."""
    registry = {t: c for t, c in wire.Message._registry.items() if t != "dropped"}
    monkeypatch.setattr(wire.Message, "_registry", registry)
    with pytest.raises(wire.UnknownMessageType, match="'dropped'") as e:
        wire.unpack(bytes.fromhex(GOLDEN["dropped"]), expect=wire.Actions)
    assert e.value.reason == "type"


def test_control_for_every_camera_and_no_good_seq():
    c = wire.Control(robot="r", camera="", kind="refresh", reason="startup", last_good_seq=-1)
    assert wire.Control.from_bytes(c.to_bytes()) == c


def test_reasons_are_distinct_tags():
    classes = [wire.MalformedMessage, wire.TruncatedMessage, wire.Oversized, wire.UnknownVersion,
               wire.UnknownMessageType, wire.WrongMessageType, wire.FieldError, wire.ShapeError]
    assert len({c.reason for c in classes}) == len(classes)
    assert all(issubclass(c, wire.WireError) for c in classes)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), float("-inf")])
def test_a_non_finite_float_is_a_field_error(bad):
    """Found by the fuzzer: a NaN timing decoded into a Telemetry that was not even equal
    to itself; no field carries NaN or infinity."""
    body = {"v": wire.PROTOCOL_VERSION, "t": "telemetry", "source": "edge:r0", "counters": {},
            "timings": {"encode_ms.p50": bad}, "ts": 0.0}
    with pytest.raises(wire.FieldError, match="not a finite number"):
        wire.unpack(msgpack.packb(body), expect=wire.Telemetry)
    body["timings"], body["ts"] = {}, bad
    with pytest.raises(wire.FieldError, match="not a finite number"):
        wire.unpack(msgpack.packb(body), expect=wire.Telemetry)
