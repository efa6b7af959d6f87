"""Sizes read from payload headers before decoding, and decoders refusing a mismatch."""

from __future__ import annotations

import dataclasses
import struct
import zlib

import numpy as np
import pytest

from codec.api import CorruptPayload
from codec.baselines import headers
from codec.baselines.synthetic import synthetic_frame
from codec.registry import make_decoder, make_encoder

STILL = {"jpeg": headers.jpeg_size, "png": headers.png_size, "webp": headers.webp_size,
         "jp2": headers.jp2_size}
VIDEO = {"h264": headers.h264_sizes, "h265": headers.hevc_sizes}


@pytest.mark.parametrize("name", sorted(STILL))
@pytest.mark.parametrize("hw", [(64, 96), (48, 80)])
def test_still_headers_read_the_encoded_size(name, hw):
    frame = make_encoder(name).encode(synthetic_frame(*hw, t=1))
    assert STILL[name](frame.payload) == hw


@pytest.mark.parametrize("name", sorted(VIDEO))
def test_every_key_frame_sps_declares_the_cropped_size(name):
    enc = make_encoder(name, gop=2)
    sizes = [VIDEO[name](enc.encode(synthetic_frame(50, 78, t=t)).payload) for t in range(4)]
    assert sizes == [[(50, 78)], [], [(50, 78)], []]  # IDRs carry an SPS, P-frames none


def claim(name: str, payload: bytes, side: int) -> bytes:
    """The payload with its own header rewritten to claim side x side."""
    p = bytearray(payload)
    if name == "jpeg":
        struct.pack_into(">HH", p, p.find(b"\xff\xc0") + 5, side, side)
    elif name == "png":
        struct.pack_into(">II", p, 16, side, side)  # the IHDR CRC is then wrong: still refused
    elif name == "webp":
        struct.pack_into("<HH", p, 26, side, side)
    elif name == "jp2":
        at = p.find(b"\xff\x4f\xff\x51") + 8
        struct.pack_into(">II", p, at, side, side)
    return bytes(p)


@pytest.mark.parametrize("name", sorted(STILL))
def test_a_payload_claiming_another_size_is_refused_before_decode(name, monkeypatch):
    import cv2

    frame = make_encoder(name).encode(synthetic_frame(64, 64, t=1))
    bad = dataclasses.replace(frame, payload=claim(name, frame.payload, 8192))
    assert STILL[name](bad.payload) == (8192, 8192)

    def imdecode(*a):
        raise AssertionError("imdecode reached")

    monkeypatch.setattr(cv2, "imdecode", imdecode)
    with pytest.raises(CorruptPayload, match="declares 8192x8192, frame header says 64x64"):
        make_decoder(name).decode(bad)


@pytest.mark.parametrize("name", sorted(STILL))
def test_another_format_under_this_codec_name_is_refused(name):
    other = "png" if name != "png" else "jpeg"
    frame = make_encoder(other).encode(synthetic_frame(64, 64, t=1))
    with pytest.raises(CorruptPayload):
        make_decoder(name).decode(dataclasses.replace(frame, codec=name))


@pytest.mark.parametrize("name", sorted(VIDEO))
def test_a_parameter_set_of_another_size_is_refused_before_decode(name):
    big = make_encoder(name, preset="ultrafast").encode(synthetic_frame(512, 512, t=0))
    enc, dec = make_encoder(name), make_decoder(name)
    first = enc.encode(synthetic_frame(64, 64, t=0))
    np.testing.assert_equal(dec.decode(first).shape, (64, 64, 3))
    p = enc.encode(synthetic_frame(64, 64, t=1))
    # A real 512x512 key frame under a 64x64 header; a P-frame with that SPS spliced in.
    with pytest.raises(CorruptPayload, match="parameter set declares 512x512"):
        make_decoder(name).decode(dataclasses.replace(first, payload=big.payload,
                                                      state_checksum=big.state_checksum))
    spliced = big.payload + p.payload
    chain = zlib.crc32(spliced, zlib.crc32(first.payload))
    with pytest.raises(CorruptPayload, match="parameter set declares 512x512"):
        dec.decode(dataclasses.replace(p, payload=spliced, state_checksum=chain))


@pytest.mark.parametrize("data", [b"", b"\xff\xd8\xff", b"\xff\xd8\xff\xc0\x00", b"\x89PNG",
                                  b"RIFF\0\0\0\0WEBPVP8X", b"\xff\x4f\xff\x51\0\0"])
def test_truncated_headers_are_corrupt_payloads(data):
    for read in STILL.values():
        with pytest.raises(CorruptPayload):
            read(data)


def test_an_sps_of_zero_bits_is_a_corrupt_payload_not_a_hang():
    with pytest.raises(CorruptPayload):
        headers.h264_sizes(b"\x00\x00\x01\x67" + b"\x00" * 64)
    assert headers.h264_sizes(b"no start code") == []
