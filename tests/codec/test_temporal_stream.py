"""The temporal prior in the stream: same images as its base model, exact across
processes, its context covered by the coding-state checksum, refresh after a loss."""


import numpy as np
import pytest
from other_process import decode_elsewhere

from codec.api import CorruptPayload, StateMismatch, StreamGap
from codec.baselines.synthetic import synthetic_frame
from codec.learned import SparcDecoder, SparcEncoder
from codec.zoo import _finish, initial_model
from sparc_stream.wire import Frame

STATE = np.linspace(-1, 1, 9).astype(np.float32)

PERTURB = """
def perturbed(lm):
    import torch
    from codec.zoo import _finish
    with torch.random.fork_rng():
        torch.manual_seed(3)
        with torch.no_grad():
            for p in lm.model.temporal.parameters():
                p.add_(torch.randn_like(p) * 0.02)
    return _finish(lm.model, {**lm.manifest, "model_id": "sparc-temporal-test"})
"""
exec(PERTURB)


@pytest.fixture(scope="module")
def temporal_model():
    """The initial temporal model with a non-trivial prior (its heads start at zero)."""
    return perturbed(initial_model("sparc-temporal"))  # noqa: F821 (defined by exec)


def _frames(n, start=0):
    return [synthetic_frame(128, 128, t=start + i) for i in range(n)]


def test_temporal_frames_decode_to_the_base_models_images(temporal_model, sparc_model):
    assert temporal_model.model.temporal is not None
    enc, dec = SparcEncoder(temporal_model, mask_ratio=0.4), SparcDecoder(temporal_model,
                                                                          mask_ratio=0.4)
    base_enc = SparcEncoder(sparc_model, mask_ratio=0.4)
    base_dec = SparcDecoder(sparc_model, mask_ratio=0.4)
    for i, img in enumerate(_frames(4)):
        frame = enc.encode(img, STATE)
        assert (frame.payload[1] & 2 == 2) == (i > 0), "every frame after the refresh uses it"
        assert np.array_equal(dec.decode(frame, STATE),
                              base_dec.decode(base_enc.encode(img, STATE), STATE))


def test_decoding_in_another_process_with_other_thread_count_is_identical(temporal_model,
                                                                          tmp_path):
    enc = SparcEncoder(temporal_model, mask_ratio=0.3)
    frames = [enc.encode(im, STATE) for im in _frames(3)]
    expected = SparcDecoder(temporal_model, mask_ratio=0.3)
    pixels = [expected.decode(f, STATE) for f in frames]
    model_code = PERTURB + ("from codec.zoo import initial_model\n"
                            "model = perturbed(initial_model('sparc-temporal'))\n")
    for theirs, ours in zip(decode_elsewhere(frames, tmp_path, model_code, 0.3), pixels,
                            strict=True):
        assert np.array_equal(theirs, ours)


@pytest.mark.parametrize("part", ["y_hat", "mask", "z_symbols"])
def test_corrupt_temporal_context_is_detected(temporal_model, part):
    enc, dec = SparcEncoder(temporal_model), SparcDecoder(temporal_model)
    a, b = _frames(2)
    dec.decode(enc.encode(a, STATE), STATE)
    ctx = dec.context
    setattr(ctx, part, getattr(ctx, part) + (1.0 if part == "z_symbols" else 1e-3))
    with pytest.raises((StateMismatch, CorruptPayload)):
        dec.decode(enc.encode(b, STATE), STATE)
    assert dec.context is None or dec._last_seq is None  # it reset and waits for a refresh


def test_lost_frame_then_refresh_decodes_exactly(temporal_model):
    enc, dec = SparcEncoder(temporal_model), SparcDecoder(temporal_model)
    ref = SparcDecoder(temporal_model)  # sees every frame
    for i, img in enumerate(_frames(5)):
        frame = enc.encode(img, STATE)
        expected = ref.decode(frame, STATE)
        if i == 1:
            continue  # lost on the way
        if i == 2:
            with pytest.raises(StreamGap):
                dec.decode(frame, STATE)
            enc.request_refresh()
            continue
        if i == 3:
            assert frame.refresh and frame.payload[1] & 2 == 0
        if i == 4:
            assert frame.payload[1] & 2, "the prior is back on the frame after the refresh"
        assert np.array_equal(dec.decode(frame, STATE), expected)


def test_a_refresh_frame_claiming_the_prior_is_refused(temporal_model):
    enc, dec = SparcEncoder(temporal_model), SparcDecoder(temporal_model)
    frame = enc.encode(synthetic_frame(128, 128), STATE)
    payload = bytearray(frame.payload)
    payload[1] |= 2
    with pytest.raises(CorruptPayload, match="temporal"):
        dec.decode(Frame(**{**frame.__dict__, "payload": bytes(payload)}), STATE)


def test_plain_model_refuses_temporal_frames(temporal_model, sparc_model):
    enc = SparcEncoder(temporal_model)
    enc.encode(synthetic_frame(128, 128, t=0), STATE)
    frame = enc.encode(synthetic_frame(128, 128, t=1), STATE)
    dec = SparcDecoder(_finish(sparc_model.model, {**sparc_model.manifest,
                                                   "model_id": frame.model}))
    dec.weights_hash = frame.weights_hash
    dec._last_seq = frame.seq - 1
    with pytest.raises(CorruptPayload, match="temporal"):
        dec.decode(frame, STATE)
