"""`sparc corrections` samples in policy training: tied to demo frames, delays fixed."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
from policy_fixtures import IMAGE, synthetic_demos
from test_checkpoint import _train_config

from server.policy.base import PolicyInputError
from server.policy.data import build_chunk_data, load_corrections, make_correction_batch
from server.policy.tokenizer import WordTokenizer, build_vocab
from server.policy.trainer import Trainer
from sparc_stream.types import ACTION_DIM, CAMERAS

CHUNK = 4


def _corrections_file(path, source, demos: dict[str, list[int]], seed=0):
    """A corrections file for ``source``: per demo name, the steps sampled."""
    rng = np.random.default_rng(seed)
    with h5py.File(path, "w") as f:
        f.attrs["source"] = str(source)
        for name, steps in demos.items():
            g = f.create_group(name)
            g["step"] = np.asarray(steps, np.int64)
            g["delay"] = rng.integers(1, 3, len(steps))
            g["actions"] = rng.uniform(-1, 1, (len(steps), CHUNK, ACTION_DIM)).astype(np.float32)
    return path


@pytest.fixture()
def demos():
    return synthetic_demos(n_per_task=2, length=10)


def _keys(tmp_path, demos):
    source = (tmp_path / "demos.hdf5").resolve()
    return source, [(str(source), f"demo_{i}") for i in range(len(demos))]


def test_corrections_observe_the_frames_of_their_demos(tmp_path, demos):
    data = build_chunk_data(demos, CAMERAS, 16)
    source, keys = _keys(tmp_path, demos)
    path = _corrections_file(tmp_path / "c.hdf5", source, {"demo_3": [0, 7], "demo_0": [2]})
    c = load_corrections([str(path)], data, keys)
    np.testing.assert_array_equal(c.frame, [2, 30, 37])  # demo_3 starts at frame 30
    ids = WordTokenizer(build_vocab(data.instructions), 8)(data.instructions)
    data.corrections = c
    batch = make_correction_batch(data, np.array([2, 0]), ids)
    np.testing.assert_array_equal(batch["state"].numpy(), data.state[[37, 2]])
    np.testing.assert_array_equal(batch["delay"].numpy(), c.delay[[2, 0]])
    np.testing.assert_array_equal(batch["actions"].numpy(), c.actions[[2, 0]])
    assert batch["action_mask"].all()
    assert data.summary()["corrections"] == {"lift": 1, "stack": 2}


def test_corrections_of_other_demos_or_past_the_end_are_refused(tmp_path, demos):
    data = build_chunk_data(demos, CAMERAS, 16)
    source, keys = _keys(tmp_path, demos)
    other = _corrections_file(tmp_path / "o.hdf5", tmp_path / "other.hdf5", {"demo_0": [1]})
    with pytest.raises(PolicyInputError, match="not among the demonstrations"):
        load_corrections([str(other)], data, keys)
    late = _corrections_file(tmp_path / "l.hdf5", source, {"demo_1": [10]})
    with pytest.raises(PolicyInputError, match="past its demo's end"):
        load_corrections([str(late)], data, keys)


def test_training_draws_its_share_of_each_batch_from_the_corrections(tmp_path, demos):
    data = build_chunk_data(demos, CAMERAS, 16)
    source, keys = _keys(tmp_path, demos)
    path = _corrections_file(tmp_path / "c.hdf5", source,
                             {f"demo_{i}": list(range(0, 10, 3)) for i in range(len(demos))})
    data.corrections = load_corrections([str(path)], data, keys)
    seen = []
    cfg = _train_config(tmp_path / "run", steps=2, batch=8, corrections_share=0.25,
                        max_delay=2, chunk_size=CHUNK)
    trainer = Trainer(cfg, data, CAMERAS, IMAGE)
    trainer.policy.action_loss = lambda batch, generator=None: seen.append(batch) or (
        batch["actions"].sum() * 0 + next(trainer.policy.parameters()).sum() * 0)
    trainer.train_step(0)
    (batch,) = seen
    assert len(batch["state"]) == 8
    extra = batch["actions"][-2:].numpy()  # the last quarter: correction chunks, as stored
    assert any(np.allclose(extra[0], a) for a in data.corrections.actions)
    assert batch["delay"].shape == (8,) and batch["delay"].max() <= 2
    short = _train_config(tmp_path / "short", max_delay=1, chunk_size=CHUNK)
    with pytest.raises(ValueError, match="--max-delay 2"):
        Trainer(short, data, CAMERAS, IMAGE)


def test_corrections_with_their_own_frames_are_appended_and_never_drawn_as_demos(tmp_path,
                                                                                demos):
    from server.policy.trainer import frame_weights

    data = build_chunk_data(demos, CAMERAS, 16)
    n = len(data)
    rng = np.random.default_rng(1)
    with h5py.File(tmp_path / "d.hdf5", "w") as f:
        g = f.create_group("rollout_5")
        g.attrs.update(task="stack", instruction=demos[-1].instruction)
        for c in CAMERAS:
            g[f"images/{c}"] = rng.integers(0, 256, (3, IMAGE, IMAGE, 3), dtype=np.uint8)
        g["state"] = rng.normal(size=(3, data.state.shape[1])).astype(np.float32)
        g["step"] = np.arange(3)
        g["delay"] = np.array([0, 2, 1])
        g["actions"] = rng.uniform(-1, 1, (3, CHUNK, ACTION_DIM)).astype(np.float32)
        state = g["state"][:]
    with h5py.File(tmp_path / "e.hdf5", "w") as f:  # a second file: a second episode
        g = f.create_group("rollout_9")
        g.attrs.update(task="lift", instruction=demos[0].instruction)
        for c in CAMERAS:
            g[f"images/{c}"] = rng.integers(0, 256, (2, IMAGE, IMAGE, 3), dtype=np.uint8)
        g["state"] = rng.normal(size=(2, data.state.shape[1])).astype(np.float32)
        g["step"] = np.array([1])
        g["delay"] = np.array([1])
        g["actions"] = rng.uniform(-1, 1, (1, CHUNK, ACTION_DIM)).astype(np.float32)
    episodes = len(data.tasks)
    c = load_corrections([str(tmp_path / "d.hdf5"), str(tmp_path / "e.hdf5")], data,
                         _keys(tmp_path, demos)[1])
    np.testing.assert_array_equal(c.frame, [n, n + 1, n + 2, n + 4])
    np.testing.assert_array_equal(data.state[n:n + 3], state)
    assert data.images.shape[0] == n + 5 and data.tasks[-2:] == ["stack", "lift"]
    np.testing.assert_array_equal(data.episode[n:], [episodes] * 3 + [episodes + 1] * 2)
    np.testing.assert_array_equal(data.episode_end[n:], [n + 3] * 3 + [n + 5] * 2)
    assert data.demo_frames == n
    w = frame_weights(data)
    assert w.shape == (n + 5,) and not w[n:].any() and w.sum() == pytest.approx(1.0)
