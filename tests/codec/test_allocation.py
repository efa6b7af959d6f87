"""codec.allocation: the per-position bits add up to the y bytes the coder wrote."""

from __future__ import annotations

import struct

import numpy as np

from codec.allocation import bits_and_mask, coded_bits, is_learned
from codec.baselines.synthetic import synthetic_frame
from codec.streams import open_decoders, open_encoders

STATE = np.zeros(9, np.float32)


def y_bits(payload: bytes) -> int:
    """8 x the y bytes of a learned payload (codec.learned: 10-byte header, z, then y)."""
    z_len = struct.unpack_from("<BBHHI", payload)[3]
    return 8 * (len(payload) - 10 - z_len)


def roundtrip(codec: str, **options):
    enc = open_encoders(codec, ["agentview"], options)["agentview"]
    dec = open_decoders(codec, ["agentview"], options)["agentview"]
    frame = enc.encode(synthetic_frame(128, 128), STATE)
    dec.decode(frame, STATE)
    return frame, dec


def test_bits_per_position_account_for_the_coded_y_bytes():
    frame, dec = roundtrip("hyperprior")
    bits = coded_bits(dec)
    assert bits.shape == dec.last_state.mask.shape and (bits >= 0).all()
    # ANS spends the information content plus at most a few 32-bit words.
    assert 0 <= y_bits(frame.payload) - bits.sum() < 0.05 * y_bits(frame.payload) + 64
    image_bits, kept = bits_and_mask(dec, (128, 128))
    assert image_bits.shape == kept.shape == (128, 128)
    assert np.isclose(image_bits.sum() / 16**2, bits.sum())  # y is at 1/16 of the frame
    assert np.all(kept == 1.0)  # the backbone keeps every entry


def test_masked_entries_cost_nothing():
    frame, dec = roundtrip("sparc", mask_ratio=0.5)
    bits, mask = coded_bits(dec), dec.last_state.mask
    assert 0.3 < mask.mean() < 0.7
    assert (bits[~mask] == 0).all() and bits[mask].sum() > 0
    assert 0 <= y_bits(frame.payload) - bits.sum() < 0.05 * y_bits(frame.payload) + 64


def test_classical_decoders_have_no_bit_map():
    dec = open_decoders("jpeg", ["agentview"])["agentview"]
    assert not is_learned(dec) and bits_and_mask(dec, (128, 128)) is None
