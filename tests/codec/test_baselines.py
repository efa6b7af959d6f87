"""Classical baselines behind the stream interface: round trips, knobs, streams, bad input."""

from __future__ import annotations

import dataclasses
import os
import pathlib
import subprocess
import sys
import zlib

import numpy as np
import pytest

from codec.api import (
    CorruptPayload,
    InputError,
    ModelMismatch,
    StateMismatch,
    StreamGap,
    UnknownCodec,
)
from codec.baselines.common import BadOption
from codec.baselines.synthetic import synthetic_frame
from codec.baselines.video import strip_h264_sei
from codec.registry import available, make_decoder, make_encoder
from sparc_stream.wire import Frame, pack, unpack

REPO = pathlib.Path(__file__).resolve().parents[2]
STILL = ["raw", "png", "jpeg", "webp", "jp2"]
VIDEO = ["h264", "h265"]
# Default knobs on the synthetic scene give 33-38 dB at 128x128; headers weigh more
# at 64x64 (JPEG 2000 at its default rate: ~27 dB), so the floor is lower there.
FLOOR_DB = {64: 25.0, 128: 30.0}


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float("inf") if mse == 0 else 10 * np.log10(255.0**2 / mse)


def over_wire(frame: Frame) -> Frame:
    return unpack(pack(frame), expect=Frame)


def test_every_baseline_is_registered_and_registry_stays_light():
    assert set(STILL + VIDEO) <= set(available())
    probe = ("import sys, codec.registry; "
             "heavy = [m for m in ('av', 'cv2', 'torch') if m in sys.modules]; "
             "sys.exit(str(heavy) if heavy else 0)")
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                          env={**os.environ, "PYTHONPATH": str(REPO)})
    assert done.returncode == 0, done.stderr


@pytest.mark.parametrize("size", [64, 128])
@pytest.mark.parametrize("name", ["raw", "png"])
def test_lossless_round_trip_is_exact(name, size):
    x = synthetic_frame(size, size)
    frame = make_encoder(name).encode(x)
    y = make_decoder(name).decode(over_wire(frame))
    assert np.array_equal(x, y)
    assert (frame.codec, frame.model, frame.refresh, frame.depends_on) == (name, "", True, ())
    assert frame.latent_bytes == len(frame.payload)
    assert frame.timings["encode_ms"] >= 0


@pytest.mark.parametrize("size", [64, 128])
@pytest.mark.parametrize("name", ["jpeg", "webp", "jp2"])
def test_lossy_still_round_trip(name, size):
    x = synthetic_frame(size, size)
    frame = make_encoder(name).encode(x)
    y = make_decoder(name).decode(over_wire(frame))
    assert y.shape == x.shape and y.dtype == np.uint8
    assert psnr(x, y) > FLOOR_DB[size]
    assert len(frame.payload) < x.nbytes / 4


@pytest.mark.parametrize(("name", "knob", "values"), [
    ("jpeg", "quality", [10, 50, 90]),
    ("webp", "quality", [10, 50, 90]),
    ("jp2", "rate_x1000", [10, 50, 200]),
])
def test_lower_quality_knob_spends_fewer_bytes(name, knob, values):
    x = synthetic_frame(128, 128)
    sizes, quality = [], []
    for v in values:
        frame = make_encoder(name, **{knob: v}).encode(x)
        sizes.append(len(frame.payload))
        quality.append(psnr(x, make_decoder(name).decode(frame)))
    assert sizes == sorted(sizes) and len(set(sizes)) == len(sizes), sizes
    assert quality[0] < quality[-1], quality


def test_png_compression_level_trades_bytes_not_pixels():
    x = synthetic_frame(64, 64)
    fast, small = (make_encoder("png", compression=c).encode(x) for c in (0, 9))
    assert len(small.payload) < len(fast.payload)
    assert np.array_equal(make_decoder("png").decode(small), x)


def test_still_decoders_read_any_knob_and_odd_sizes():
    x = synthetic_frame(63, 65)
    decoder = make_decoder("jpeg")
    for q in (5, 95):
        assert psnr(x, decoder.decode(make_encoder("jpeg", quality=q).encode(x))) > 20


def _stream(name: str, n: int = 10, size: int = 64, **options):
    encoder, decoder = make_encoder(name, **options), make_decoder(name)
    return encoder, decoder, [synthetic_frame(size, size, t=t) for t in range(n)]


@pytest.mark.parametrize("name", VIDEO)
def test_video_decodes_every_frame_with_zero_delay(name):
    encoder, decoder, images = _stream(name, gop=4)
    keys = set()
    for t, x in enumerate(images):
        frame = over_wire(encoder.encode(x))  # one frame in -> one frame out, no flush
        y = decoder.decode(frame)  # ... and one picture back, now
        assert frame.seq == t and psnr(x, y) > FLOOR_DB[64]
        assert frame.latent_bytes == len(frame.payload)
        assert {"convert_ms", "encode_ms"} <= set(frame.timings)
        if frame.refresh:
            keys.add(t)
            assert frame.depends_on == ()
        else:
            assert frame.depends_on == (t - 1,)
    assert {0, 4, 8} <= keys and keys != set(range(10))


@pytest.mark.parametrize("name", VIDEO)
def test_p_frames_are_cheaper_than_key_frames(name):
    encoder, _, images = _stream(name, gop=1000)
    frames = [encoder.encode(x) for x in images]
    assert [f.refresh for f in frames] == [True] + [False] * 9
    assert max(len(f.payload) for f in frames[1:]) < len(frames[0].payload)


@pytest.mark.parametrize("name", VIDEO)
def test_dropped_frame_gives_stream_gap_and_refresh_recovers(name):
    encoder, decoder, images = _stream(name, gop=1000)
    decoder.decode(encoder.encode(images[0]))
    decoder.decode(encoder.encode(images[1]))
    encoder.encode(images[2])  # lost on the way
    with pytest.raises(StreamGap):
        decoder.decode(encoder.encode(images[3]))
    with pytest.raises(StreamGap):  # still no key frame: keeps refusing
        decoder.decode(encoder.encode(images[4]))
    encoder.request_refresh()
    key = encoder.encode(images[5])
    assert key.refresh and key.depends_on == ()
    for t in (5, 6, 7):
        frame = key if t == 5 else encoder.encode(images[t])
        assert psnr(images[t], decoder.decode(frame)) > FLOOR_DB[64]


@pytest.mark.parametrize("name", VIDEO)
def test_video_rate_knobs(name):
    def total(**options):
        encoder, _, images = _stream(name, n=5, **options)
        return sum(len(encoder.encode(x).payload) for x in images)

    assert total(crf=40) < total(crf=28) < total(crf=18)
    assert total(bitrate=30_000) < total(bitrate=1_000_000)


def test_video_size_change_restarts_with_a_key_frame():
    encoder, decoder = make_encoder("h264"), make_decoder("h264")
    decoder.decode(encoder.encode(synthetic_frame(64, 64)))
    frame = encoder.encode(synthetic_frame(32, 48))
    assert frame.refresh and decoder.decode(frame).shape == (32, 48, 3)


def test_h264_sei_is_stripped_and_other_units_kept():
    sps, sei = b"\x00\x00\x00\x01\x67\x42\x00", b"\x00\x00\x01\x06\x05\x10"
    idr = b"\x00\x00\x01\x65\x88"
    assert strip_h264_sei(sps + sei + idr) == sps + idr
    first = make_encoder("h264").encode(synthetic_frame(64, 64)).payload
    nal_types = {first[i + 3] & 0x1F for i in range(len(first) - 3)
                 if first[i:i + 3] == b"\x00\x00\x01"}
    assert 6 not in nal_types and {7, 8, 5} <= nal_types


@pytest.mark.parametrize("name", STILL + VIDEO)
@pytest.mark.parametrize("bad", [
    np.zeros((32, 32, 3), np.float32),
    np.zeros((32, 32, 4), np.uint8),
    np.zeros((32, 32), np.uint8),
    np.zeros((0, 32, 3), np.uint8),
    [[0, 0, 0]],
], ids=["float32", "rgba", "grey", "empty", "list"])
def test_bad_images_raise_input_error(name, bad):
    with pytest.raises(InputError):
        make_encoder(name).encode(bad)


@pytest.mark.parametrize("name", VIDEO)
def test_video_needs_even_sizes(name):
    with pytest.raises(InputError, match="multiple of 2"):
        make_encoder(name).encode(synthetic_frame(63, 64))


def test_h265_refuses_a_size_libx265_cannot_code():
    with pytest.raises(InputError, match="cannot open"):
        make_encoder("h265").encode(synthetic_frame(8, 8))


def _damage(frame: Frame, payload: bytes) -> Frame:
    return dataclasses.replace(frame, payload=payload)


@pytest.mark.parametrize("name", STILL + VIDEO)
@pytest.mark.parametrize("how", ["truncated", "random", "empty"])
def test_corrupt_payload_is_detected(name, how):
    frame = make_encoder(name).encode(synthetic_frame(64, 64))
    payload = {"truncated": frame.payload[: len(frame.payload) // 2],
               # One byte longer: any bytes of the exact length are valid raw pixels.
               "random": np.random.default_rng(1).bytes(len(frame.payload) + 1),
               "empty": b""}[how]
    with pytest.raises(CorruptPayload):
        make_decoder(name).decode(_damage(frame, payload))


@pytest.mark.parametrize("name", VIDEO)
def test_bitstream_the_decoder_rejects_is_corrupt_payload(name):
    # Garbage whose checksum matches gets past the chain check and reaches FFmpeg.
    frame = make_encoder(name).encode(synthetic_frame(64, 64))
    junk = np.random.default_rng(2).bytes(300)
    with pytest.raises(CorruptPayload, match="does not decode"):
        make_decoder(name).decode(dataclasses.replace(frame, payload=junk,
                                                      state_checksum=zlib.crc32(junk)))


@pytest.mark.parametrize("name", VIDEO)
def test_p_frame_from_another_stream_state_is_state_mismatch(name):
    # An encoder restarted without a refresh: same seqs, different references.
    a, decoder, images = _stream(name, n=2, gop=1000)
    b = make_encoder(name, gop=1000)
    decoder.decode(a.encode(images[0]))
    b.encode(images[1])
    with pytest.raises(StateMismatch):
        decoder.decode(b.encode(images[0]))


@pytest.mark.parametrize("name", VIDEO)
def test_video_decoder_forgets_state_after_corruption(name):
    encoder, decoder, images = _stream(name, n=4, gop=1000)
    decoder.decode(encoder.encode(images[0]))
    p = encoder.encode(images[1])
    with pytest.raises(StateMismatch):
        decoder.decode(_damage(p, p.payload[: len(p.payload) // 2]))
    with pytest.raises(StreamGap):
        decoder.decode(encoder.encode(images[2]))
    encoder.request_refresh()
    assert psnr(images[3], decoder.decode(encoder.encode(images[3]))) > 30


def test_frame_of_another_codec_is_refused():
    frame = make_encoder("jpeg").encode(synthetic_frame(32, 32))
    with pytest.raises(ModelMismatch):
        make_decoder("png").decode(frame)


@pytest.mark.parametrize("make", [make_encoder, make_decoder])
def test_unknown_codec(make):
    with pytest.raises(UnknownCodec, match="jpeg"):
        make("jpeg-xl")


@pytest.mark.parametrize(("name", "options"), [
    ("jpeg", {"quality": 0}), ("jpeg", {"quality": 101}), ("jpeg", {"quality": "high"}),
    ("webp", {"quality": True}), ("png", {"compression": 10}), ("jp2", {"rate_x1000": 0}),
    ("h264", {"crf": 52}), ("h264", {"crf": 20, "bitrate": 100_000}),
    ("h265", {"gop": 0}), ("h264", {"preset": "warp"}),
])
def test_bad_options_raise_bad_option(name, options):
    with pytest.raises(BadOption):
        make_encoder(name, **options)
