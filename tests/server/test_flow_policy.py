"""The default flow policy: shapes, learning, gradients to images, determinism, bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from policy_fixtures import INSTRUCTIONS, batch, fit, observation, tiny_config

from server.policy.base import PolicyInputError
from server.policy.flow import FlowPolicy
from server.policy.modules import random_shift
from sparc_stream.types import ACTION_DIM, CAMERAS


def test_infer_returns_a_chunk_in_the_action_box(policy):
    chunk = policy.infer(observation())
    assert chunk.actions.shape == (policy.chunk_size, ACTION_DIM)
    assert chunk.actions.dtype == np.float32
    assert np.all(np.abs(chunk.actions) <= 1.0)
    assert chunk.obs_seq == 7
    assert chunk.timings["infer_ms"] > 0


def test_action_loss_is_a_finite_scalar(policy):
    loss = policy.action_loss(batch(policy))
    assert loss.shape == () and torch.isfinite(loss)


def test_loss_falls_when_overfitting_a_tiny_batch(policy):
    data = batch(policy, b=4)
    fixed = torch.Generator()

    def held_out_loss() -> float:
        # Same flow noise and times before and after, so the two figures compare.
        policy.eval()
        with torch.no_grad():
            return float(policy.action_loss(data, generator=fixed.manual_seed(123)))

    before = held_out_loss()
    fit(policy, data, steps=30, lr=3e-3)
    after = held_out_loss()
    # Measured: ~0.69x after 30 steps; an untrained or gradient-less model stays at ~1x.
    assert after < 0.8 * before, (before, after)


@pytest.mark.parametrize("mode", ["train", "eval"])
def test_gradient_reaches_every_camera_image(policy, mode):
    policy.train(mode == "train")
    data = batch(policy)
    data["images"].requires_grad_(True)
    policy.action_loss(data).backward()
    grad = data["images"].grad
    assert grad is not None and torch.all(torch.isfinite(grad))
    per_camera = grad.abs().sum(dim=(0, 2, 3, 4))
    assert torch.all(per_camera > 0), per_camera


def test_inference_is_deterministic_and_follows_the_seed(policy):
    obs = observation()
    a = policy.infer(obs).actions
    b = policy.infer(obs).actions
    np.testing.assert_array_equal(a, b)
    other = FlowPolicy(tiny_config(seed=1))
    other.load_state_dict(policy.state_dict())
    assert not np.array_equal(other.infer(obs).actions, a)


def test_infer_leaves_training_mode_as_it_was(policy):
    policy.train()
    policy.infer(observation())
    assert policy.training


def test_instruction_changes_the_answer(policy):
    # The untrained model still has to read the words it is given.
    lift = policy.infer(observation(task="lift")).actions
    stack = policy.infer(observation(task="stack")).actions
    assert not np.array_equal(lift, stack)


def test_action_mask_averages_over_valid_steps_only(policy):
    policy.eval()
    data = batch(policy)
    g = torch.Generator()

    def loss(mask):
        data["action_mask"] = mask
        with torch.no_grad():
            return float(policy.action_loss(data, generator=g.manual_seed(0)))

    head = torch.zeros(4, policy.chunk_size, dtype=torch.bool)
    head[:, :5] = True
    everything = loss(torch.ones_like(head))
    first, rest = loss(head), loss(~head)
    assert first != pytest.approx(rest)  # the mask selects different steps...
    # ...and the two halves' means, weighted by their sizes, make the whole mean.
    n = policy.chunk_size
    assert (5 * first + (n - 5) * rest) / n == pytest.approx(everything, rel=1e-5)


def test_strings_and_ids_give_the_same_loss(policy):
    policy.eval()
    data = batch(policy)
    texts = [INSTRUCTIONS["lift"]] * 2 + [INSTRUCTIONS["stack"]] * 2
    g = torch.Generator()
    with_ids = policy.action_loss(data, generator=g.manual_seed(0))
    data.pop("instruction_ids")
    data["instruction"] = texts
    assert torch.equal(policy.action_loss(data, generator=g.manual_seed(0)), with_ids)


def test_random_shift_is_an_exact_integer_crop():
    x = torch.arange(2 * 3 * 8 * 8, dtype=torch.float32).view(2, 3, 8, 8)
    shifted = random_shift(x, pad=2, generator=torch.Generator().manual_seed(0))
    padded = torch.nn.functional.pad(x, (2, 2, 2, 2), mode="replicate")
    for i in range(2):
        crops = [padded[i, :, dy:dy + 8, dx:dx + 8] for dy in range(5) for dx in range(5)]
        assert any(torch.allclose(shifted[i], c, atol=1e-4) for c in crops)


def test_bad_observations_are_refused_with_a_reason(policy):
    obs = observation()
    del obs.images[CAMERAS[1]]
    with pytest.raises(PolicyInputError, match="lacks cameras"):
        policy.infer(obs)
    obs = observation()
    obs.images[CAMERAS[0]] = obs.images[CAMERAS[0]].astype(np.float32)
    with pytest.raises(PolicyInputError, match="uint8"):
        policy.infer(obs)
    obs = observation()
    obs.state = np.zeros(5, np.float32)
    with pytest.raises(PolicyInputError, match="state"):
        policy.infer(obs)


def test_bad_batches_are_refused_with_a_reason(policy):
    data = batch(policy)
    data["actions"] = data["actions"][:, :3]
    with pytest.raises(PolicyInputError, match="actions"):
        policy.action_loss(data)
    data = batch(policy)
    data["images"] = data["images"][:, :2]
    with pytest.raises(PolicyInputError, match="images"):
        policy.action_loss(data)


def test_trailing_padding_does_not_change_the_loss(policy):
    policy.eval()
    data = batch(policy)
    g = torch.Generator()
    padded = policy.action_loss(data, generator=g.manual_seed(0))
    ids = data["instruction_ids"]
    longest = int((ids != 0).sum(dim=1).max())
    assert longest < ids.shape[1]  # the batch really carries padding
    data["instruction_ids"] = ids[:, :longest]
    assert torch.allclose(policy.action_loss(data, generator=g.manual_seed(0)), padded)


def test_spatial_softmax_finds_a_bright_spot():
    from server.policy.modules import SpatialSoftmax

    layer = SpatialSoftmax(channels=1, k=1)
    with torch.no_grad():
        layer.keypoints.weight.fill_(1.0)
        layer.keypoints.bias.zero_()
    x = torch.zeros(1, 1, 9, 9)
    x[0, 0, 2, 6] = 50.0  # row 2 (y), column 6 (x): a near-one-hot softmax
    xy = layer(x)[0]
    assert xy.tolist() == pytest.approx([(6 / 8) * 2 - 1, (2 / 8) * 2 - 1], abs=1e-3)


def test_keypoint_tokens_join_the_prefix_and_pass_gradients():
    torch.manual_seed(0)
    policy = FlowPolicy(tiny_config(keypoints=4))
    assert policy.camera_encoder.tokens == 2 * 2 + 1
    data = batch(policy)
    data["images"].requires_grad_(True)
    policy.action_loss(data).backward()
    assert policy.camera_encoder.softmax.keypoints.weight.grad.abs().sum() > 0
    assert data["images"].grad.abs().sum() > 0
