"""Property-based fuzzing of the wire decoder (issue 10, item 5): for every message type,
any bytes either decode to a valid message of that type or raise a WireError.

Inputs are random bytes, mutations of a real message (flips, truncations, splices) and
well-formed msgpack maps of the right version and type with hostile field values. The
default run is a short one; ``-m slow`` runs 100k inputs per message type.
"""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sparc_stream import wire
from sparc_stream.types import ACTION_DIM

FAST, SLOW = 200, 100_000
STATE = np.linspace(-1, 1, 9, dtype=np.float32)
SAMPLES: dict[type[wire.Message], wire.Message] = {
    wire.Frame: wire.Frame(codec="jpeg", model="", weights_hash="", height=64, width=64, seq=3,
                           refresh=False, depends_on=(2,), state_checksum=7,
                           payload=b"\xff\xd8\xff" + bytes(64), latent_bytes=67,
                           robot="robot0", camera="agentview", capture_ns=5,
                           timings={"encode_ms": 1.5}, obs_seq=3),
    wire.Obs: wire.Obs(seq=1, capture_ns=2, robot="robot0", task="lift", instruction="lift it",
                       state=STATE, cameras=("agentview", "robot0_eye_in_hand"), height=64,
                       width=64),
    wire.RawFrame: wire.RawFrame(robot="robot0", camera="agentview", seq=1, capture_ns=2,
                                 image=np.zeros((4, 6, 3), np.uint8)),
    wire.Actions: wire.Actions(robot="robot0", obs_seq=1,
                               actions=np.zeros((4, ACTION_DIM), np.float32),
                               timings={"policy_ms": 2.0}, server_id="s1"),
    wire.Control: wire.Control(robot="robot0", camera="", kind="refresh", reason="gap",
                               last_good_seq=-1),
    wire.ObsDropped: wire.ObsDropped(robot="robot0", obs_seq=1, reason="decode_failed",
                                     server_id="s1"),
    wire.Telemetry: wire.Telemetry(source="edge:robot0", counters={"sent.frame": 3},
                                   timings={"encode_ms.p50": 1.0}, ts=1.5),
}

scalars = st.one_of(st.none(), st.booleans(), st.integers(-(2**63), 2**64 - 1),
                    st.floats(allow_nan=True), st.text(max_size=20), st.binary(max_size=40))
values = st.recursive(scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=8), inner, max_size=4)),
    max_leaves=8)
arrays = st.builds(lambda d, s, b: msgpack.ExtType(1, msgpack.packb([d, s, b])),
                   st.sampled_from(["uint8", "float32", "bool", "object", "<f8", "int64"]),
                   st.lists(st.integers(-2, 2**40), max_size=4), st.binary(max_size=64))


def mutations(good: bytes) -> st.SearchStrategy[bytes]:
    flips = st.lists(st.tuples(st.integers(0, len(good) - 1), st.integers(0, 255)),
                     min_size=1, max_size=6)
    return st.one_of(
        st.binary(max_size=2 * len(good)),
        flips.map(lambda fs: bytes(_flip(bytearray(good), fs))),
        st.integers(0, len(good)).map(lambda n: good[:n]),
        st.tuples(st.integers(0, len(good)), st.binary(max_size=64)).map(
            lambda t: good[:t[0]] + t[1] + good[t[0]:]),
    )


def _flip(data: bytearray, flips) -> bytearray:
    for i, v in flips:
        data[i] = v
    return data


def hostile_fields(msg: wire.Message) -> st.SearchStrategy[bytes]:
    """The message's own map, with some fields replaced by arbitrary values or arrays."""
    body = msgpack.unpackb(msg.to_bytes(), raw=False, ext_hook=msgpack.ExtType)
    names = sorted(k for k in body if k not in ("v", "t"))
    replaced = st.dictionaries(st.sampled_from(names + ["extra"]), st.one_of(values, arrays),
                               min_size=1, max_size=3)
    return replaced.map(lambda r: msgpack.packb({**body, **r}, use_bin_type=True))


def _fuzz(cls: type[wire.Message], examples: int) -> None:
    good = SAMPLES[cls].to_bytes()

    @settings(max_examples=examples, deadline=None, database=None,
              suppress_health_check=list(HealthCheck))
    @given(data=st.one_of(mutations(good), hostile_fields(SAMPLES[cls])))
    def run(data):
        try:
            msg = wire.unpack(data, expect=cls)
        except wire.WireError:
            return
        assert isinstance(msg, cls)
        assert wire.unpack(msg.to_bytes(), expect=cls) == msg  # what decodes, re-encodes

    run()


@pytest.mark.parametrize("cls", list(SAMPLES), ids=lambda c: c.TYPE)
def test_hostile_bytes_raise_only_wire_errors(cls):
    _fuzz(cls, FAST)


@pytest.mark.slow
@pytest.mark.timeout(0)
@pytest.mark.parametrize("cls", list(SAMPLES), ids=lambda c: c.TYPE)
def test_hostile_bytes_raise_only_wire_errors_100k(cls):
    _fuzz(cls, SLOW)


def test_every_message_type_is_fuzzed():
    assert set(SAMPLES) == set(wire.Message._registry.values())
