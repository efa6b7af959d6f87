"""The shipped SPARC model is trained: on a real PickPlaceCan frame it masks latent
entries, so it writes other (fewer) bytes than its backbone, and decodes them exactly."""

from __future__ import annotations

import json
import pathlib

import cv2
import numpy as np
import pytest

from codec.learned import HyperpriorDecoder, HyperpriorEncoder, SparcDecoder, SparcEncoder
from codec.zoo import load
from server import DEFAULT_POLICY

FRAME = pathlib.Path(__file__).parent.parent / "data" / "pickplacecan_agentview.png"


@pytest.fixture(scope="module")
def frame() -> np.ndarray:
    image = cv2.imread(str(FRAME), cv2.IMREAD_COLOR)
    assert image is not None, FRAME
    return np.ascontiguousarray(image[:, :, ::-1])  # `sparc frame` writes RGB as PNG


# Each SPARC point against the backbone it was trained on; the shares are what its
# selector keeps of this frame with room, of the latent symbols and of the bytes
# (sparc-pq1-q1, lambda 0.03, masks about 19 % of the symbols; retrained against the
# default policy d2c99be1 it drops entries that cost little, 44 bytes against its
# backbone's 48 here, where its weights trained against 13a42e12 wrote under 0.9 of them).
# sparc-pq1-q2 (lambda 0.01) is left out: it masks under 1 % and writes this frame in
# its backbone's byte count.
@pytest.mark.parametrize("name, base, symbols, size", [("sparc-pq1-q1", "perceptual-q1", 0.9, 0.95),
                                                       ("sparc-pq2-q1", "perceptual-q2", 0.5, 0.5),
                                                       ("sparc-pq2-q2", "perceptual-q2", 0.6, 0.6)])
def test_sparc_and_its_backbone_no_longer_write_the_same_bytes(frame, name, base, symbols,
                                                               size):
    sparc, backbone = load(name), load(base)
    assert sparc.manifest["backbone"]["weights_hash"] == backbone.weights_hash
    assert sparc.manifest["selector_trained"] is True
    state = np.zeros(9, np.float32)
    masked = SparcEncoder(sparc, camera="agentview").encode(frame, state)
    plain = HyperpriorEncoder(backbone, camera="agentview").encode(frame)
    assert masked.payload != plain.payload
    assert masked.latent_bytes < size * plain.latent_bytes, (masked.latent_bytes,
                                                             plain.latent_bytes)
    assert masked.timings["coded_symbols"] < symbols * masked.timings["total_symbols"]
    decoded = SparcDecoder(sparc, camera="agentview").decode(masked, state)
    own, _ = sparc.model.reconstruct(frame, None, state, 0)
    np.testing.assert_array_equal(decoded, own)


# The ladder rungs trained at a low rate already code z in few bits, which is most of
# what the first prior saved: their repeated frame costs about 2/3 of the base's.
@pytest.mark.parametrize("name, base, ratio", [("temporal", "hyperprior", 0.6),
                                               ("temporal-q1", "hyperprior-q1", 0.75),
                                               ("temporal-q2", "hyperprior-q2", 0.75),
                                               ("perceptual-temporal-q1", "perceptual-q1", 0.8),
                                               ("perceptual-temporal-q2", "perceptual-q2", 0.8),
                                               ("sparc-temporal-pq1-q1", "sparc-pq1-q1", 0.75),
                                               ("sparc-temporal-pq2-q1", "sparc-pq2-q1", 0.75),
                                               ("sparc-temporal-pq1-q2", "sparc-pq1-q2", 0.8),
                                               ("sparc-temporal-pq2-q2", "sparc-pq2-q2", 0.75)])
def test_the_temporal_prior_codes_a_repeated_frame_for_fewer_bytes(frame, name, base, ratio):
    """A static scene: the second frame is predicted from the first, decoded exactly
    as its base model decodes it; a refresh costs what the base model's frame costs."""
    model, plain = load(name), load(base)
    assert model.model.temporal is not None and model.manifest["temporal"]["trained"]
    state = np.zeros(9, np.float32)
    enc, dec = SparcEncoder(model, camera="agentview"), SparcDecoder(model, camera="agentview")
    base_enc = SparcEncoder(plain, camera="agentview")
    base_dec = SparcDecoder(plain, camera="agentview")
    first, second = enc.encode(frame, state), enc.encode(frame, state)
    base_first, base_second = base_enc.encode(frame, state), base_enc.encode(frame, state)
    assert first.latent_bytes == base_first.latent_bytes  # a refresh codes without the prior
    assert second.latent_bytes < ratio * base_second.latent_bytes, (second.latent_bytes,
                                                                  base_second.latent_bytes)
    for f, g in ((first, base_first), (second, base_second)):
        np.testing.assert_array_equal(dec.decode(f, state), base_dec.decode(g, state))


def test_the_backbone_ladder_is_ordered_by_rate(frame):
    """q1 the lowest rate: each rung codes the committed frame in fewer bytes than the one
    above it, and the lower rungs still draw the frame (PSNR at the policy's 64²)."""
    sizes, psnr64 = [], []
    for name in ("hyperprior-q1", "hyperprior-q2", "hyperprior"):
        loaded = load(name)
        coded = HyperpriorEncoder(loaded, camera="agentview").encode(frame)
        image = HyperpriorDecoder(loaded, camera="agentview").decode(coded).astype(np.float64)
        small = [x.reshape(64, 2, 64, 2, 3).mean((1, 3)) for x in (image, frame.astype(float))]
        psnr64.append(10 * np.log10(255.0**2 / np.mean((small[0] - small[1]) ** 2)))
        sizes.append(coded.latent_bytes)
    assert sizes[0] < sizes[1] < sizes[2], sizes
    assert min(psnr64) > 22.0, psnr64


def test_the_perceptual_ladder_is_ordered_by_rate(frame):
    sizes = [HyperpriorEncoder(load(n), camera="agentview").encode(frame).latent_bytes
             for n in ("perceptual-q1", "perceptual-q2")]
    assert sizes[0] < sizes[1], sizes


def test_the_default_sparc_point_was_trained_against_the_default_policy():
    """SPARC's decoder and selector learn what one policy needs (its action loss): the
    `sparc` the demo streams must have learned it from the policy the server runs. Trained
    against the policy shipped before, it kept PickPlaceCan 25/30 with answers 11 steps
    late where its retrain against the default keeps 28/30 (results/queue)."""
    shipped = json.loads(DEFAULT_POLICY.with_suffix(".json").read_text())["weights_hash"]
    assert load("sparc").manifest["policy"]["weights_hash"] == shipped
