"""Demonstrations as (frame, expert chunk) samples."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from policy_fixtures import IMAGE, synthetic_demos

from server.policy.base import PolicyInputError
from server.policy.data import build_chunk_data, make_batch
from server.policy.modules import resize
from server.policy.tokenizer import WordTokenizer, build_vocab
from sparc_stream.types import CAMERAS


def test_chunks_stop_at_the_episode_end():
    demos = synthetic_demos(n_per_task=1, length=10)
    data = build_chunk_data(demos, CAMERAS, 16)
    ids = WordTokenizer(build_vocab(data.instructions), 8)(data.instructions)
    last_of_first = 9
    batch = make_batch(data, np.array([last_of_first - 2, 10]), chunk=4, instruction_ids=ids)
    np.testing.assert_array_equal(batch["action_mask"][0].numpy(), [True, True, True, False])
    # Padded steps repeat the episode's last action, never the next episode's first.
    np.testing.assert_array_equal(batch["actions"][0, 3].numpy(), demos[0].actions[-1])
    np.testing.assert_array_equal(batch["actions"][1].numpy(), demos[1].actions[:4])
    assert batch["images"].shape == (2, len(CAMERAS), 3, 16, 16)
    assert not torch.equal(batch["instruction_ids"][0], batch["instruction_ids"][1])


def test_stored_frames_match_the_policys_own_downscaling():
    demos = synthetic_demos(n_per_task=1, length=3)
    data = build_chunk_data(demos, CAMERAS, 16)
    frame = torch.from_numpy(demos[0].images[CAMERAS[1]][2]).permute(2, 0, 1)[None].float() / 255
    expected = resize(frame, 16)[0]
    got = torch.from_numpy(data.images[2, 1]).float() / 255
    assert got.shape == expected.shape == (3, 16, 16)
    assert (got - expected).abs().max() <= 0.5 / 255 + 1e-6
    assert IMAGE != 16  # the check above really downscaled


def test_demos_without_a_camera_are_refused():
    demos = synthetic_demos(n_per_task=1, length=3)
    del demos[1].images[CAMERAS[2]]
    with pytest.raises(PolicyInputError, match="lacks cameras"):
        build_chunk_data(demos, CAMERAS, 16)


def test_tokenizer_maps_unknown_words_and_pads():
    tok = WordTokenizer(build_vocab(["pick up the cube"]), 6)
    ids = tok(["Pick up the BANANA"])[0].tolist()
    assert ids[:4] == [tok.vocab.index("pick"), tok.vocab.index("up"), tok.vocab.index("the"), 1]
    assert ids[4:] == [0, 0]


def test_balanced_sampling_gives_each_task_the_same_share():
    from server.policy.trainer import frame_weights

    short = synthetic_demos(n_per_task=1, length=5)[:1]  # lift: 5 frames
    long = synthetic_demos(n_per_task=2, length=30)[2:]  # stack: 2 x 30 frames
    data = build_chunk_data(short + long, CAMERAS, 16)
    w = frame_weights(data)
    tasks = np.asarray(data.tasks)[data.episode]
    assert w.sum() == pytest.approx(1.0)
    assert w[tasks == "lift"].sum() == pytest.approx(0.5)
    assert w[tasks == "stack"].sum() == pytest.approx(0.5)
