"""Training-time real-time chunking: per-token flow time and the committed prefix."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from policy_fixtures import batch, fit, observation, tiny_config

from server.policy.base import PolicyInputError
from server.policy.flow import FlowPolicy
from sparc_stream.types import ACTION_DIM


@pytest.fixture
def delay_policy() -> FlowPolicy:
    torch.manual_seed(0)
    return FlowPolicy(tiny_config(max_delay=4))


def test_delay_weights_favour_small_delays_and_sum_to_one():
    w = tiny_config(max_delay=4).delay_weights()
    assert len(w) == 5 and abs(sum(w) - 1) < 1e-9
    assert all(a > b for a, b in zip(w, w[1:], strict=False))
    assert tiny_config().delay_weights() == [1.0]


def test_max_delay_must_leave_actions_to_predict():
    with pytest.raises(ValueError, match="max_delay"):
        tiny_config(max_delay=16).validate()


def test_per_example_time_equals_the_same_time_on_every_token(policy):
    b = batch(policy)
    prefix, pad = policy.encode_observation(b["images"], b["state"], b["instruction_ids"])
    x = torch.randn(4, policy.chunk_size, ACTION_DIM)
    t = torch.rand(4)
    one = policy.velocity(prefix, pad, x, t)
    per_token = policy.velocity(prefix, pad, x, t[:, None].expand(4, policy.chunk_size))
    torch.testing.assert_close(one, per_token)


def test_committed_actions_are_inputs_not_targets(delay_policy):
    """Committed tokens leave the loss exactly as masked ones do (masking them again
    changes nothing), but unlike masked ones they enter the model clean at time 1."""
    delay_policy.eval()
    b = batch(delay_policy)
    g = lambda: torch.Generator().manual_seed(3)  # noqa: E731
    d = torch.tensor([0, 1, 3, 4])
    committed = torch.arange(delay_policy.chunk_size)[None, :] < d[:, None]
    loss = delay_policy.action_loss({**b, "delay": d}, generator=g())
    remasked = delay_policy.action_loss({**b, "delay": d, "action_mask": ~committed},
                                        generator=g())
    torch.testing.assert_close(loss, remasked)
    masked_only = delay_policy.action_loss(
        {**b, "delay": torch.zeros(4, dtype=torch.long), "action_mask": ~committed},
        generator=g())
    assert not torch.isclose(loss, masked_only)


def test_sampling_keeps_the_committed_prefix_and_conditions_on_it(delay_policy):
    obs = observation()
    free = delay_policy.infer(obs).actions
    committed = np.linspace(-0.5, 0.5, 3 * ACTION_DIM, dtype=np.float32).reshape(3, ACTION_DIM)
    chunk = delay_policy.infer(dataclasses.replace(obs, committed=committed)).actions
    np.testing.assert_allclose(chunk[:3], committed, atol=1e-5)
    assert not np.allclose(chunk[3:], free[3:])
    empty = delay_policy.infer(dataclasses.replace(
        obs, committed=np.zeros((0, ACTION_DIM), np.float32))).actions
    np.testing.assert_array_equal(empty, free)


def test_a_prefix_the_policy_was_not_trained_for_is_refused(policy, delay_policy):
    obs = observation()
    with pytest.raises(PolicyInputError, match="at most 0"):
        policy.infer(dataclasses.replace(obs, committed=np.zeros((2, ACTION_DIM))))
    with pytest.raises(PolicyInputError, match="at most 4"):
        delay_policy.infer(dataclasses.replace(obs, committed=np.zeros((5, ACTION_DIM))))
    with pytest.raises(PolicyInputError, match="must be"):
        delay_policy.infer(dataclasses.replace(obs, committed=np.zeros((2, 3))))
    with pytest.raises(PolicyInputError, match="finite"):
        delay_policy.infer(dataclasses.replace(
            obs, committed=np.full((2, ACTION_DIM), np.nan)))


def test_training_with_delays_learns_to_continue_the_committed_prefix(delay_policy):
    """Every chunk holds one constant action v that nothing in the observation reveals:
    only the committed prefix does. After training with drawn delays, a sample given two
    committed actions at v continues at v; one given none cannot know it."""
    torch.manual_seed(1)
    b = batch(delay_policy, b=16)
    b["images"] = b["images"][:1].expand_as(b["images"]).contiguous()
    b["state"] = b["state"][:1].expand_as(b["state"]).contiguous()
    b["instruction_ids"] = b["instruction_ids"][:1].expand_as(b["instruction_ids"])
    v = torch.linspace(-0.8, 0.8, 16)
    b["actions"] = v[:, None, None].expand(16, delay_policy.chunk_size, ACTION_DIM).contiguous()
    delay_policy.set_normalization(torch.zeros(9), torch.ones(9), torch.zeros(ACTION_DIM),
                                   torch.full((ACTION_DIM,), 0.5))
    fit(delay_policy, b, steps=250, lr=2e-3)
    delay_policy.eval()
    errors_with, errors_without = [], []
    for target in (-0.6, 0.6):
        committed = np.full((2, ACTION_DIM), target, np.float32)
        images = b["images"][:1]
        ids = b["instruction_ids"][:1]
        with_prefix = delay_policy.sample(images, b["state"][:1], ids,
                                          torch.Generator().manual_seed(0),
                                          torch.from_numpy(committed)[None])[0, 2:]
        without = delay_policy.sample(images, b["state"][:1], ids,
                                      torch.Generator().manual_seed(0))[0, 2:]
        errors_with.append((with_prefix - target).abs().mean().item())
        errors_without.append((without - target).abs().mean().item())
    assert np.mean(errors_with) < 0.5 * np.mean(errors_without), (errors_with, errors_without)


def test_rtc_prefix_weights_follow_the_papers_exponential_schedule():
    from server.policy.flow import prefix_weights

    w = prefix_weights(2, 6, 10).tolist()
    assert w[:2] == [1.0, 1.0] and w[6:] == [0.0] * 4
    assert w[2] == pytest.approx(0.8 * np.expm1(0.8) / (np.e - 1), rel=1e-6)
    assert all(a > b for a, b in zip(w[1:6], w[2:7], strict=True))
    assert prefix_weights(0, 0, 4).tolist() == [0.0] * 4  # nothing to follow


def test_rtc_guidance_steers_an_untrained_policy_towards_the_previous_chunk(policy):
    obs = observation()
    previous = np.full((8, ACTION_DIM), 0.5, np.float32)
    free = policy.infer(obs).actions
    guided = dataclasses.replace(policy.config, guidance="rtc")
    policy.config = guided
    chunk = policy.infer(dataclasses.replace(obs, committed=previous[:3],
                                             previous=previous)).actions
    assert np.abs(chunk[:3] - 0.5).mean() < 0.5 * np.abs(free[:3] - 0.5).mean()
    # Without a previous chunk (the episode's first observation) it samples as before.
    np.testing.assert_allclose(policy.infer(obs).actions, free, atol=1e-6)
    with pytest.raises(ValueError, match="guidance"):
        dataclasses.replace(guided, guidance="bogus").validate()


def test_rtc_guidance_follows_the_committed_prefix_alone_as_the_real_time_robot_sends_it(
        policy):
    """The robot sends only what it is committed to: an RTC-guided policy (trained without
    delays) steers towards that, advertises a chunk less one as what it takes, and refuses
    more; unguided, the same policy takes none."""
    obs = observation()
    committed = np.full((5, ACTION_DIM), 0.5, np.float32)
    assert policy.max_committed == 0
    with pytest.raises(PolicyInputError, match="conditions on at most 0"):
        policy.infer(dataclasses.replace(obs, committed=committed))
    free = policy.infer(obs).actions
    policy.config = dataclasses.replace(policy.config, guidance="rtc")
    assert policy.max_committed == policy.chunk_size - 1
    chunk = policy.infer(dataclasses.replace(obs, committed=committed)).actions
    assert np.abs(chunk[:5] - 0.5).mean() < 0.5 * np.abs(free[:5] - 0.5).mean()
    too_many = np.full((policy.chunk_size, ACTION_DIM), 0.5, np.float32)
    with pytest.raises(PolicyInputError, match="RTC guidance can steer towards"):
        policy.infer(dataclasses.replace(obs, committed=too_many))
