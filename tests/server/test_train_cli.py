"""`sparc train policy` end to end on a small robomimic-layout file (no simulator)."""

from __future__ import annotations

import json

import pytest
from policy_fixtures import IMAGE, observation, synthetic_demos

from server.policy import load_policy
from server.policy.checkpoint import checkpoints
from sparc_stream.cli import main

pytest.importorskip("h5py")


@pytest.fixture
def demo_file(tmp_path):
    from sparc_stream.dataset import DemoWriter

    path = tmp_path / "demos.hdf5"
    with DemoWriter(path, env_args={"env_name": "Lift"}, compression=None) as w:
        for i, d in enumerate(synthetic_demos(n_per_task=1, length=12)):
            w.add(d.task, d.instruction, d.images, d.state, d.actions, seed=1000 + i)
    return path


TINY = ["--d-model", "32", "--n-layers", "1", "--n-heads", "4", "--input-size", "16",
        "--cnn-channels", "8", "16", "--cnn-strides", "2", "2", "--batch", "4",
        "--warmup", "1", "--checkpoint-minutes", "0", "--threads", "1"]


def test_train_then_resume_from_the_command_line(demo_file, tmp_path, capsys):
    out = tmp_path / "run"
    args = ["train", "policy", "--data", str(demo_file), "--out", str(out), *TINY]
    assert main([*args, "--steps", "4", "--checkpoint-every", "2"]) == 0
    assert [s for s, _ in checkpoints(out)] == [2, 4]
    assert main([*args, "--steps", "6", "--checkpoint-every", "2", "--resume"]) == 0
    assert [s for s, _ in checkpoints(out)][-1] == 6
    record = json.loads((out / "ckpt_0000006.json").read_text())
    assert record["data"]["files"] == [str(demo_file)]
    assert record["data"]["summary"]["episodes"] == 2
    assert record["data"]["seeds"] == {"lift": [1000, 1000, 1], "stack": [1001, 1001, 1]}
    assert record["train"]["args"]["steps"] == 6
    log = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    assert log and all(row["loss"] > 0 for row in log)
    policy = load_policy(out)
    assert policy.image_size == IMAGE and policy.config.d_model == 32
    assert policy.infer(observation()).actions.shape == (16, 7)


def test_missing_data_files_are_named(tmp_path):
    from server.policy.base import PolicyInputError

    with pytest.raises(PolicyInputError, match="nothing_here"):
        main(["train", "policy", "--data", str(tmp_path / "nothing_here.hdf5"),
              "--out", str(tmp_path / "run"), "--steps", "1"])


def _report(weights_hash: str) -> dict:
    lift = {"successes": 9, "episodes": 10, "success_rate": 0.9, "wilson95": [0.6, 0.98],
            "seeds": [42, 51], "max_steps": 150, "mean_steps_success": 40.0, "wall_s": 1.0}
    return {"weights_hash": weights_hash, "codec": None, "seed": 42, "episodes_per_task": 10,
            "execute": 8, "lockstep": True, "argv": ["sparc", "eval"], "wall_s": 1.0,
            "tasks": {"lift": lift}}


def test_export_ships_weights_with_their_own_eval_only(demo_file, tmp_path):
    out = tmp_path / "run"
    assert main(["train", "policy", "--data", str(demo_file), "--out", str(out), *TINY,
                 "--steps", "2"]) == 0
    trained = load_policy(out)
    good, bad = tmp_path / "good.json", tmp_path / "bad.json"
    good.write_text(json.dumps(_report(trained.weights_hash)))
    bad.write_text(json.dumps(_report("0" * 64)))
    zoo = tmp_path / "zoo" / "default_policy"
    from server.policy.base import CheckpointError

    with pytest.raises(CheckpointError, match="measured on weights"):
        main(["export", "policy", "--checkpoint", str(out), "--eval", str(bad),
              "--out", str(zoo)])
    assert main(["export", "policy", "--checkpoint", str(out), "--eval", str(good),
                 "--out", str(zoo), "--note", "tiny test run"]) == 0
    shipped = load_policy(zoo.with_suffix(".safetensors"))
    assert shipped.weights_hash == trained.weights_hash
    manifest = json.loads(zoo.with_suffix(".json").read_text())
    assert manifest["evaluation"][0]["tasks"]["lift"]["successes"] == 9
    assert manifest["training"]["step"] == 2
    assert manifest["data"]["files"] == [str(demo_file)]
    assert manifest["notes"] == ["tiny test run"]

    # The same weights again with a new report: the weights file is left alone, byte for
    # byte and untouched on disk; only the manifest changes.
    weights = zoo.with_suffix(".safetensors")
    before, stat = weights.read_bytes(), weights.stat()
    assert main(["export", "policy", "--checkpoint", str(out), "--eval", str(good),
                 "--out", str(zoo), "--note", "re-exported"]) == 0
    assert weights.read_bytes() == before
    assert (weights.stat().st_mtime_ns, weights.stat().st_ino) == (stat.st_mtime_ns, stat.st_ino)
    assert json.loads(zoo.with_suffix(".json").read_text())["notes"] == ["re-exported"]


def test_temporal_models_are_named_after_their_ladder():
    from codec.streams import family
    from server.codec_train_cli import temporal_name

    names = {n: temporal_name(n) for n in ("hyperprior", "hyperprior-q2", "sparc-q3",
                                            "perceptual-q2", "mine")}
    assert names == {"hyperprior": "temporal", "hyperprior-q2": "temporal-q2",
                     "sparc-q3": "sparc-temporal-q3", "perceptual-q2": "perceptual-temporal-q2",
                     "mine": "mine-temporal"}
    assert family("sparc", {"weights": names["perceptual-q2"]}) == "perceptual-temporal"
    # a composed backbone point belongs to the temporal ladder, as the bare prior does
    assert family("sparc", {"weights": names["hyperprior-q2"]}) == "temporal"


def test_export_ships_the_flow_steps_its_reports_measured(demo_file, tmp_path):
    """`--flow-steps` changes the Euler steps the shipped manifest samples with; a report
    measured with other steps is refused, and re-exporting the shipped file keeps its
    training record."""
    out = tmp_path / "run"
    assert main(["train", "policy", "--data", str(demo_file), "--out", str(out), *TINY,
                 "--steps", "2"]) == 0
    trained = load_policy(out)
    zoo = tmp_path / "zoo" / "default_policy"
    assert main(["export", "policy", "--checkpoint", str(out), "--out", str(zoo)]) == 0
    trained_steps = trained.config.flow_steps
    fewer = trained_steps - 1
    old, new = tmp_path / "old.json", tmp_path / "new.json"
    old.write_text(json.dumps(_report(trained.weights_hash)))  # no flow_steps: the trained
    new.write_text(json.dumps({**_report(trained.weights_hash), "flow_steps": fewer}))
    from server.policy.base import CheckpointError

    shipped = zoo.with_suffix(".safetensors")
    with pytest.raises(CheckpointError, match=f"measured with {trained_steps} Euler steps"):
        main(["export", "policy", "--checkpoint", str(shipped), "--eval", str(old),
              "--flow-steps", str(fewer), "--out", str(zoo)])
    assert main(["export", "policy", "--checkpoint", str(shipped), "--eval", str(new),
                 "--flow-steps", str(fewer), "--out", str(zoo)]) == 0
    assert load_policy(shipped).config.flow_steps == fewer
    manifest = json.loads(zoo.with_suffix(".json").read_text())
    assert manifest["training"]["step"] == 2 and manifest["source_checkpoint"] != str(shipped)
    assert manifest["data"]["files"] == [str(demo_file)]
