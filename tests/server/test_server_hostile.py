"""Hostile or stale input to the server daemon: nothing a peer sends may stop it, and a
frozen camera never reaches the policy (issue 10, items 2 and 3).

The daemon runs on a loopback session (tests/server/server_rig.py); each test sends
one bad message, checks it was counted and dropped, then that the next observation is
still served. Rig.close() asserts no thread of the daemon died.
"""

from __future__ import annotations

import dataclasses
import struct
import time

import cv2
import pytest
from server_rig import CAMS, image, small_policy, wait_for

from codec.api import CorruptPayload
from codec.baselines.image import JpegDecoder
from codec.baselines.synthetic import synthetic_frame
from codec.registry import make_encoder
from sparc_stream.config import ConfigError
from sparc_stream.daemon_config import ServerConfig


def jpeg_claiming(side: int, total: int = 64 * 1024, size: int = 128) -> bytes:
    """A real size x size JPEG whose SOF says side x side, padded with comments to ``total``."""
    data = bytearray(make_encoder("jpeg").encode(synthetic_frame(size, size, t=0)).payload)
    sof = data.find(b"\xff\xc0")
    struct.pack_into(">HH", data, sof + 5, side, side)
    pad = bytearray()
    while len(data) + len(pad) < total:
        n = min(65533, total - len(data) - len(pad) - 4)
        pad += b"\xff\xfe" + struct.pack(">H", n + 2) + b"c" * n
    return bytes(data[:2] + pad + data[2:])


class Flaky:
    """A real decoder that raises what a library might (PyAV's RuntimeError) on chosen frames."""

    fail_seqs: set[int] = set()

    def __init__(self, inner) -> None:
        self.inner, self.calls = inner, 0

    def decode(self, frame, state=None):
        self.calls += 1
        if frame.seq in Flaky.fail_seqs:
            raise RuntimeError(f"libav said no to frame {frame.seq}")
        return self.inner.decode(frame, state)

    def reset(self) -> None:
        self.inner.reset()


def send(rig, enc, seq: int, bad: dict | None = None) -> None:
    rig.obs(seq)
    for c in CAMS:
        frame = enc[c].encode(image(seq))
        rig.frame(c, (bad or {}).get(c, frame), seq)


def test_the_60000_sof_jpeg_is_a_typed_error_not_a_cv2_error():
    good = make_encoder("jpeg").encode(synthetic_frame(128, 128, t=0))
    bad = dataclasses.replace(good, payload=jpeg_claiming(60000, total=0))
    with pytest.raises(CorruptPayload, match="declares 60000x60000"):
        JpegDecoder().decode(bad)


def test_a_64kb_jpeg_claiming_8192_is_refused_before_decode(monkeypatch):
    payload = jpeg_claiming(8192)
    assert len(payload) == 64 * 1024
    good = make_encoder("jpeg").encode(synthetic_frame(128, 128, t=0))

    def imdecode(*a):
        raise AssertionError("imdecode reached")

    monkeypatch.setattr(cv2, "imdecode", imdecode)
    with pytest.raises(CorruptPayload, match="declares 8192x8192"):
        JpegDecoder().decode(dataclasses.replace(good, payload=payload))


def test_an_untyped_decoder_error_drops_the_frame_and_serving_goes_on(rig_factory):
    Flaky.fail_seqs = {1}
    rig = rig_factory("h264", wrap=Flaky)
    enc = {c: make_encoder("h264") for c in CAMS}
    send(rig, enc, 0)
    assert wait_for(lambda: rig.answered() == [0])
    send(rig, enc, 1)  # frame 1 of every camera raises RuntimeError inside the decoder
    assert wait_for(lambda: rig.metrics.counter("errors.decode.RuntimeError") == 2)
    assert all(rig.metrics.counter(f"decode_errors.{c}.unexpected") == 1 for c in CAMS)
    assert wait_for(lambda: sorted(c.camera for c in rig.controls.all()) == sorted(CAMS))
    for c in CAMS:  # the refresh the server asked for
        enc[c].request_refresh()
    send(rig, enc, 2)
    assert wait_for(lambda: rig.answered() == [0, 2])
    assert rig.supervisor.failed is None and not rig.stop.is_set()


def test_a_crafted_jpeg_through_the_daemon_is_counted_and_serving_goes_on(rig_factory):
    rig = rig_factory("jpeg")
    enc = {c: make_encoder("jpeg") for c in CAMS}
    good = enc[CAMS[0]].encode(image(0))
    send(rig, enc, 0, bad={CAMS[0]: dataclasses.replace(
        good, payload=jpeg_claiming(60000, total=0, size=32))})
    assert wait_for(lambda: rig.metrics.counter(f"decode_errors.{CAMS[0]}.corrupt") == 1)
    send(rig, enc, 1)
    assert wait_for(lambda: rig.answered() == [1])


def test_frames_over_the_deployment_limits_are_refused_before_decode(rig_factory):
    rig = rig_factory("jpeg", wrap=Flaky, max_payload_bytes=32 * 1024, inbox_bytes=2**20)
    Flaky.fail_seqs = set()
    enc = {c: make_encoder("jpeg") for c in CAMS}
    good = enc[CAMS[0]].encode(image(0))
    huge = dataclasses.replace(good, height=8192, width=8192, payload=jpeg_claiming(8192))
    send(rig, enc, 0, bad={CAMS[0]: huge})
    assert wait_for(lambda: rig.metrics.counter("rejected.frame.size") == 1)
    long = dataclasses.replace(good, payload=good.payload + b"\0" * 40_000)
    send(rig, enc, 1, bad={CAMS[0]: long})
    assert wait_for(lambda: rig.metrics.counter("rejected.frame.oversized") == 1)
    send(rig, enc, 2)
    assert wait_for(lambda: rig.answered() == [2])
    assert rig.daemon._decoders[CAMS[0]].calls == 1  # only the good frame of obs 2 was decoded


def test_observations_over_the_image_limit_are_refused(rig_factory):
    rig = rig_factory("jpeg", max_image_side=16)
    rig.obs(0)  # 32x32
    assert wait_for(lambda: rig.metrics.counter("rejected.obs.size") == 1)


def test_an_untyped_policy_error_drops_the_observation_and_serving_goes_on(rig_factory):
    class Crashing:
        def __init__(self) -> None:
            self.inner = small_policy()
            self.cameras = self.inner.cameras

        def infer(self, observation):
            if observation.seq == 0:
                raise RuntimeError("shape mismatch in a layer")
            return self.inner.infer(observation)

    rig = rig_factory("jpeg", policy=Crashing())
    enc = {c: make_encoder("jpeg") for c in CAMS}
    send(rig, enc, 0)
    assert wait_for(lambda: rig.metrics.counter("errors.policy.RuntimeError") == 1)
    send(rig, enc, 1)
    assert wait_for(lambda: rig.answered() == [1])


def test_an_observation_with_a_frozen_camera_is_refused_and_the_stream_stays(rig_factory):
    rig = rig_factory("h264")
    enc = {c: make_encoder("h264") for c in CAMS}
    send(rig, enc, 0)
    assert wait_for(lambda: rig.answered() == [0])
    rig.obs(1)
    frozen = time.time_ns() - int(1.5e9)  # captured 1.5 s before the obs; the limit is 1 s
    rig.frame(CAMS[0], enc[CAMS[0]].encode(image(1)), 1, capture_ns=frozen)
    rig.frame(CAMS[1], enc[CAMS[1]].encode(image(1)), 1)
    assert wait_for(lambda: rig.metrics.counter(f"refused.stale_camera.{CAMS[0]}") == 1)
    send(rig, enc, 2)  # decoded for the stream's memory: the next P-frames still decode
    assert wait_for(lambda: rig.answered() == [0, 2])
    assert rig.controls.all() == []  # no refresh was needed


@pytest.mark.parametrize("field,value", [("max_image_side", 0), ("max_image_side", 9000),
                                         ("max_payload_bytes", 0), ("inbox_bytes", 10)])
def test_limits_are_validated(field, value):
    with pytest.raises(ConfigError, match=field):
        ServerConfig(**{field: value}).validate()
