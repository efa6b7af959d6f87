"""Checkpoints: safetensors round trip, hash checks, and resuming exactly where a run stopped."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from policy_fixtures import IMAGE, observation, synthetic_demos
from safetensors.torch import load_file, save_file

from server.policy import CheckpointError, load_policy
from server.policy.checkpoint import checkpoints, save_policy, train_state_path
from server.policy.data import build_chunk_data
from server.policy.trainer import TrainConfig, Trainer
from sparc_stream.types import CAMERAS


def test_save_load_round_trip_gives_identical_actions(policy, tmp_path):
    path = save_policy(policy, tmp_path / "p.safetensors")
    loaded = load_policy(path)
    assert loaded.weights_hash == policy.weights_hash
    assert loaded.config == policy.config
    obs = observation()
    np.testing.assert_array_equal(loaded.infer(obs).actions, policy.infer(obs).actions)
    # A run directory and the sidecar name resolve to the same weights.
    assert load_policy(tmp_path / "p.json").weights_hash == policy.weights_hash


def test_the_safetensors_header_is_written_in_one_order(policy, tmp_path):
    from safetensors.torch import save

    from server.policy.checkpoint import canonical_header

    data = save({"b": torch.ones(3), "a": torch.zeros(2, dtype=torch.int64)},
                metadata={"format": "f", "model_id": "m"})
    n = int.from_bytes(data[:8], "little")
    header = json.loads(data[8:8 + n])
    # The library's metadata map has no fixed order: build the other order by hand.
    shuffled = {k: dict(reversed(v.items())) if isinstance(v, dict) else v
                for k, v in reversed(header.items())}
    text = json.dumps(shuffled, separators=(",", ":")).encode()
    other = len(text).to_bytes(8, "little") + text + data[8 + n:]
    assert other != data and canonical_header(other) == canonical_header(data)
    path = save_policy(policy, tmp_path / "p.safetensors")
    assert canonical_header(path.read_bytes()) == path.read_bytes()
    assert load_policy(path).weights_hash == policy.weights_hash


def test_a_changed_policy_is_rewritten(policy, tmp_path):
    path = save_policy(policy, tmp_path / "p.safetensors")
    with torch.no_grad():
        policy.action_out.bias.add_(1.0)
    save_policy(policy, path)
    assert load_policy(path).weights_hash == policy.weights_hash


def test_weights_that_do_not_match_the_sidecar_are_refused(policy, tmp_path):
    path = save_policy(policy, tmp_path / "p.safetensors")
    tensors = load_file(str(path))
    tensors["action_out.bias"] = tensors["action_out.bias"] + 1.0
    save_file(tensors, str(path))
    with pytest.raises(CheckpointError, match="hash"):
        load_policy(path)


def test_missing_or_foreign_sidecars_are_refused(policy, tmp_path):
    path = save_policy(policy, tmp_path / "p.safetensors")
    record = json.loads(path.with_suffix(".json").read_text())
    record["model_id"] = "someone-else/9"
    path.with_suffix(".json").write_text(json.dumps(record))
    with pytest.raises(CheckpointError, match="model"):
        load_policy(path)
    path.with_suffix(".json").unlink()
    with pytest.raises(CheckpointError, match="sidecar"):
        load_policy(path)
    with pytest.raises(CheckpointError, match="no complete"):
        load_policy(tmp_path)


def _train_config(out, **overrides) -> TrainConfig:
    values = dict(out=str(out), steps=6, batch=4, warmup=2, checkpoint_every=3,
                  checkpoint_minutes=0, keep=0, log_every=1, d_model=32, n_layers=2,
                  n_heads=4, input_size=16, flow_steps=4, shift_pad=2, cnn_channels=(8, 16),
                  cnn_strides=(2, 2))
    values.update(overrides)
    return TrainConfig(**values)


@pytest.fixture(scope="module")
def data():
    return build_chunk_data(synthetic_demos(), CAMERAS, 16)


def _trainer(cfg, data) -> Trainer:
    return Trainer(cfg, data, CAMERAS, IMAGE)


def test_resume_continues_bit_for_bit(tmp_path, data):
    straight = _trainer(_train_config(tmp_path / "a"), data)
    final_a = straight.run()
    assert [s for s, _ in checkpoints(tmp_path / "a")] == [3, 6]

    # Interrupt a second run after its step-3 checkpoint, then resume it.
    cfg = _train_config(tmp_path / "b")
    first = _trainer(cfg, data)
    first.run()
    for path in (tmp_path / "b" / "ckpt_0000006.safetensors",
                 tmp_path / "b" / "ckpt_0000006.json",
                 train_state_path(tmp_path / "b" / "ckpt_0000006.safetensors")):
        path.unlink()
    resumed = _trainer(_train_config(tmp_path / "b", resume=True), data)
    assert resumed.step == 3
    final_b = resumed.run()
    assert resumed.step == 6
    a, b = load_file(str(final_a)), load_file(str(final_b))
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    sidecar = json.loads(final_b.with_suffix(".json").read_text())
    assert sidecar["train"]["step"] == 6


def test_a_run_directory_is_not_overwritten_without_resume(tmp_path, data):
    _trainer(_train_config(tmp_path, steps=3), data).run()
    with pytest.raises(CheckpointError, match="--resume"):
        _trainer(_train_config(tmp_path, steps=3), data)


def test_training_stores_dataset_normalization_and_vocab(tmp_path, data):
    path = _trainer(_train_config(tmp_path, steps=2), data).run()
    policy = load_policy(path)
    np.testing.assert_allclose(policy.state_norm.mean.numpy(), data.state.mean(0), rtol=1e-5)
    np.testing.assert_allclose(policy.action_norm.mean.numpy(), data.actions.mean(0),
                               rtol=1e-5, atol=1e-7)
    assert {"pick", "stack", "green"} <= set(policy.config.vocab)


def test_keep_prunes_old_checkpoints(tmp_path, data):
    _trainer(_train_config(tmp_path, steps=9, keep=2), data).run()
    assert [s for s, _ in checkpoints(tmp_path)] == [6, 9]
    assert not train_state_path(tmp_path / "ckpt_0000003.safetensors").exists()
