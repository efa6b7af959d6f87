"""Property-based fuzzing of every codec decoder (issue 10, item 5): whatever the payload,
a decoder returns an image of the header's size or raises a CodecError, nothing else.

Payloads are mutations of a real frame (byte flips, truncation, splices, random tails)
or random bytes; the learned codecs' payload CRC is recomputed over the hostile body
so it reaches the entropy decoder. The default run is a short one; ``-m slow`` runs
100k inputs per decoder.
"""

from __future__ import annotations

import dataclasses
import struct
import zlib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from codec.api import CodecError
from codec.baselines.synthetic import synthetic_frame
from codec.registry import make_decoder, make_encoder

CLASSICAL = ["raw", "png", "jpeg", "webp", "jp2", "h264", "h265"]
LEARNED = ["hyperprior", "sparc"]
SIZE = 64
FAST, SLOW = 40, 100_000
_HEADER = struct.Struct("<BBHHI")  # codec.learned's payload header


def payloads(good: bytes) -> st.SearchStrategy[bytes]:
    flips = st.lists(st.tuples(st.integers(0, max(0, len(good) - 1)), st.integers(0, 255)),
                     min_size=1, max_size=8)
    return st.one_of(
        st.binary(max_size=2 * len(good) + 16),
        flips.map(lambda fs: _flip(good, fs)),
        st.integers(0, len(good)).map(lambda n: good[:n]),
        st.tuples(st.integers(0, len(good)), st.binary(max_size=256)).map(
            lambda t: good[:t[0]] + t[1] + good[t[0]:]),
    )


def _flip(data: bytes, flips) -> bytes:
    out = bytearray(data)
    for i, v in flips:
        out[i] = v
    return bytes(out)


def recrc(payload: bytes) -> bytes:
    """A learned payload with its CRC recomputed over whatever body it now has."""
    if len(payload) < _HEADER.size:
        return payload
    version, flags, ratio, z_len, _ = _HEADER.unpack_from(payload)
    body = payload[_HEADER.size:]
    return _HEADER.pack(version, flags, ratio, z_len, zlib.crc32(body)) + body


class Target:
    def __init__(self, name: str, model=None) -> None:
        kw = {"model": model} if model is not None else {}
        self.name, self.kw = name, kw
        enc = make_encoder(name, **kw)
        self.frames = [enc.encode(synthetic_frame(SIZE, SIZE, t=t)) for t in range(2)]

    def check(self, payload: bytes, refresh: bool) -> None:
        dec = make_decoder(self.name, **self.kw)
        key, p_frame = self.frames
        if not refresh:  # a P-frame (or a learned frame with memory) on a decoder in step
            dec.decode(key)
        base = key if refresh else p_frame
        if self.name in LEARNED:
            payload = recrc(payload)
        frame = dataclasses.replace(base, payload=payload)
        try:
            image = dec.decode(frame)
        except CodecError:
            return
        assert isinstance(image, np.ndarray) and image.shape == (SIZE, SIZE, 3)


@pytest.fixture(scope="module")
def targets():
    return {}


def _target(targets, name, request) -> Target:
    if name not in targets:
        model = None
        if name in LEARNED:
            model = request.getfixturevalue(f"{name}_model")
        targets[name] = Target(name, model)
    return targets[name]


def _fuzz(target: Target, examples: int) -> None:
    good = target.frames[1].payload

    @settings(max_examples=examples, deadline=None, database=None,
              suppress_health_check=list(HealthCheck))
    @given(payload=payloads(good), refresh=st.booleans())
    def run(payload, refresh):
        target.check(payload, refresh)

    run()


@pytest.mark.parametrize("name", CLASSICAL + LEARNED)
def test_hostile_payloads_raise_only_codec_errors(name, targets, request):
    _fuzz(_target(targets, name, request), FAST)


@pytest.mark.slow
@pytest.mark.timeout(0)
@pytest.mark.parametrize("name", CLASSICAL + LEARNED)
def test_hostile_payloads_raise_only_codec_errors_100k(name, targets, request):
    _fuzz(_target(targets, name, request), SLOW)
