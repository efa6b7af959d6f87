"""The SPARC stream codec: exact round trips, masking, determinism and typed errors."""

import dataclasses
import json

import numpy as np
import pytest
from other_process import decode_elsewhere

from codec.api import (
    CorruptPayload,
    InputError,
    ModelMismatch,
    StateMismatch,
    StreamGap,
    UnknownCodec,
)
from codec.baselines.synthetic import synthetic_frame
from codec.learned import SparcDecoder, SparcEncoder
from codec.registry import make_encoder
from sparc_stream.wire import Frame, pack, unpack

STATE = np.linspace(-1, 1, 9).astype(np.float32)


def _pair(model, **kw):
    return SparcEncoder(model, **kw), SparcDecoder(model, **kw)


def test_round_trip_equals_the_models_own_reconstruction(sparc_model):
    enc, dec = _pair(sparc_model, camera=1, mask_ratio=0.5)
    memory = None
    for t in range(3):
        img = synthetic_frame(128, 128, t=t)
        frame = unpack(pack(enc.encode(img, STATE)), expect=Frame)
        out = dec.decode(frame, STATE)
        expected, cs = sparc_model.model.reconstruct(img, memory, STATE, 1, 0.5)
        assert np.array_equal(out, expected)
        assert cs.checksum == frame.state_checksum
        memory = enc.memory.tensor()
    assert frame.depends_on == (frame.seq - 1,) and not frame.refresh


def test_masking_half_of_y_codes_half_the_symbols_and_fewer_bytes(costly_model, image):
    full = SparcEncoder(costly_model, mask_ratio=0.0).encode(image, STATE)
    half = SparcEncoder(costly_model, mask_ratio=0.5).encode(image, STATE)
    assert half.timings["coded_symbols"] == full.timings["total_symbols"] / 2
    z_len = int.from_bytes(full.payload[4:6], "little")
    y_full, y_half = full.latent_bytes - z_len, half.latent_bytes - z_len
    assert 0.4 * y_full < y_half < 0.6 * y_full


def test_256_images_work(sparc_model):
    enc, dec = _pair(sparc_model)
    img = synthetic_frame(256, 256)
    assert dec.decode(enc.encode(img)).shape == (256, 256, 3)


def test_decoding_in_another_process_with_other_thread_count_is_identical(sparc_model, tmp_path):
    enc = SparcEncoder(sparc_model, mask_ratio=0.3)
    frames = [enc.encode(synthetic_frame(128, 128, t=s), STATE) for s in range(2)]
    expected = SparcDecoder(sparc_model, mask_ratio=0.3)
    pixels = [expected.decode(f, STATE) for f in frames]
    model_code = "from codec.zoo import initial_model\nmodel = initial_model('sparc')\n"
    for theirs, ours in zip(decode_elsewhere(frames, tmp_path, model_code, 0.3), pixels,
                            strict=True):
        assert np.array_equal(theirs, ours)


def test_corrupt_decoder_memory_is_detected(sparc_model):
    enc, dec = _pair(sparc_model)
    dec.decode(enc.encode(synthetic_frame(128, 128, t=0), STATE), STATE)
    dec.memory.items[-1] = dec.memory.items[-1] + 1e-3
    with pytest.raises(StateMismatch):
        dec.decode(enc.encode(synthetic_frame(128, 128, t=1), STATE), STATE)


def test_wrong_robot_state_on_the_decoder_is_detected(sparc_model, image):
    enc, dec = _pair(sparc_model)
    frame = enc.encode(image, STATE)
    with pytest.raises(StateMismatch):
        dec.decode(frame, STATE + np.float32(1e-4))


def test_missing_frame_raises_gap_and_refresh_recovers(sparc_model):
    enc, dec = _pair(sparc_model)
    dec.decode(enc.encode(synthetic_frame(128, 128, t=0)))
    enc.encode(synthetic_frame(128, 128, t=1))  # lost on the way
    with pytest.raises(StreamGap):
        dec.decode(enc.encode(synthetic_frame(128, 128, t=2)))
    enc.request_refresh()
    frame = enc.encode(synthetic_frame(128, 128, t=3))
    assert frame.refresh and frame.depends_on == ()
    assert dec.decode(frame).shape == (128, 128, 3)


@pytest.mark.parametrize("bad, why", [
    (np.zeros((128, 128, 3), np.float32), "dtype"),
    (np.zeros((128, 128), np.uint8), "shape"),
    (np.zeros((128, 128, 4), np.uint8), "shape"),
    (np.zeros((127, 128, 3), np.uint8), "multiple"),
    (np.zeros((96, 96, 3), np.uint8), "multiple"),
    ([[0]], "array"),
])
def test_bad_images_raise_input_error(sparc_model, bad, why):
    with pytest.raises(InputError, match=why):
        SparcEncoder(sparc_model).encode(bad)


def test_bad_state_raises_input_error(sparc_model, image):
    with pytest.raises(InputError):
        SparcEncoder(sparc_model).encode(image, np.zeros(5, np.float32))


def test_truncated_and_random_payloads_raise_corrupt_payload(sparc_model, image):
    frame = SparcEncoder(sparc_model).encode(image)
    rng = np.random.default_rng(0)
    bad = [frame.payload[:n] for n in (0, 5, len(frame.payload) - 3)]
    bad += [rng.bytes(len(frame.payload)) for _ in range(5)]
    for payload in bad:
        with pytest.raises(CorruptPayload):
            SparcDecoder(sparc_model).decode(dataclasses.replace(frame, payload=payload))


def test_model_mismatch_is_refused(sparc_model, hyperprior_model, image):
    frame = SparcEncoder(sparc_model).encode(image)
    with pytest.raises(ModelMismatch):
        SparcDecoder(hyperprior_model).decode(frame)
    with pytest.raises(ModelMismatch):
        SparcDecoder(sparc_model).decode(dataclasses.replace(frame, weights_hash="0" * 16))


def test_model_id_rides_on_refresh_frames_and_the_hash_on_every_frame(sparc_model, image):
    enc, dec = SparcEncoder(sparc_model), SparcDecoder(sparc_model)
    first, second = enc.encode(image), enc.encode(image)
    assert first.model == sparc_model.model_id and second.model == ""
    assert len(second.to_bytes()) < len(first.to_bytes()) - len(first.model) // 2
    dec.decode(first)
    dec.decode(second)  # the stream's refresh frame named the model
    with pytest.raises(ModelMismatch):  # a refresh frame must name it
        SparcDecoder(sparc_model).decode(dataclasses.replace(first, model=""))
    again = SparcDecoder(sparc_model)
    again.decode(first)
    with pytest.raises(ModelMismatch):  # the hash still refuses other weights mid-stream
        again.decode(dataclasses.replace(second, weights_hash="0" * 16))


def test_unknown_codec_is_a_typed_error():
    with pytest.raises(UnknownCodec, match="available"):
        make_encoder("no-such-codec")


def test_hyperprior_codes_every_entry(hyperprior_model, image):
    frame = make_encoder("hyperprior", model=hyperprior_model).encode(image)
    assert frame.timings["coded_symbols"] == frame.timings["total_symbols"]
    assert json.loads(json.dumps(frame.timings))  # timings are plain numbers


def test_coded_bytes_track_the_models_estimated_bits(costly_model):
    """At 256x256 (12k y entries at M=192 is the paper's 16x16 latent), the bytes of y and z
    stay within 2 % of the entropy model's -log2 p, plus a word per bitstream."""
    import torch

    img = synthetic_frame(256, 256)
    frame = SparcEncoder(costly_model, mask_ratio=0.0).encode(img, STATE)
    x = torch.from_numpy(img).permute(2, 0, 1)[None].float() / 255
    with torch.no_grad():
        out = costly_model.model.backbone.eval()(x)
    est_bytes = sum(-torch.log2(lik).sum().item() for lik in out["likelihoods"].values()) / 8
    assert est_bytes > 1000  # a realistic amount of information, not a trivial stream
    assert abs(frame.latent_bytes - est_bytes) <= 0.02 * est_bytes + 8
