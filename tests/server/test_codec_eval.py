"""`sparc eval-codec`: classical and learned codecs in one run, figures per task, one plot."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from policy_fixtures import INSTRUCTIONS, tiny_config

from server.policy.checkpoint import save_policy
from server.policy.flow import FlowPolicy
from sparc_stream.cli import main
from sparc_stream.types import ACTION_DIM, CAMERAS, STATE_DIM

pytest.importorskip("h5py")
SIZE, STEPS = 64, 17  # a learned codec codes multiples of 64; spacing 8: steps 0, 8, 16


def _demo_file(path, task, rng):
    """One demo of ``task``: a shaded table with a block sliding across it, per camera."""
    from sparc_stream.dataset import DemoWriter

    across = np.broadcast_to(np.linspace(60, 200, SIZE, dtype=np.float32), (SIZE, SIZE))
    images = {}
    for c, cam in enumerate(CAMERAS):
        frames = np.empty((STEPS, SIZE, SIZE, 3), np.uint8)
        for t in range(STEPS):
            img = np.stack([across, across.T, np.full((SIZE, SIZE), 90.0 + 30 * c)], axis=-1)
            img[10 + c:26 + c, 4 + 2 * t:20 + 2 * t] = (220, 40, 40)
            img += rng.normal(0, 6, img.shape)
            frames[t] = np.clip(img, 0, 255).astype(np.uint8)
        images[cam] = frames
    with DemoWriter(path, {"env_name": task.capitalize()}, compression=None) as w:
        w.add(task, INSTRUCTIONS[task], images,
              rng.normal(size=(STEPS, STATE_DIM)).astype(np.float32),
              np.tanh(rng.normal(size=(STEPS, ACTION_DIM))).astype(np.float32))


@pytest.fixture(scope="module")
def rd(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("codec_eval")
    rng = np.random.default_rng(0)
    files = []
    for task in ("lift", "stack"):
        files.append(str(tmp / f"heldout_{task}.hdf5"))
        _demo_file(files[-1], task, rng)
    torch.manual_seed(0)
    policy = save_policy(FlowPolicy(tiny_config(image_size=SIZE)), tmp / "policy.safetensors")
    return tmp, files, policy


def test_classical_and_learned_codecs_in_one_rate_distortion_run(rd, capsys):
    tmp, files, policy = rd
    out = tmp / "rd"
    assert main(["eval-codec", "--codec", "jpeg:quality=10", "--codec", "jpeg:quality=90",
                 "--model", "hyperprior", "--frames", *files, "--policy", str(policy),
                 "--json", str(out / "rd.json"), "--plot", str(out / "rd.png"),
                 "--threads", "1"]) == 0
    printed = capsys.readouterr().out
    report = json.loads((out / "rd.json").read_text())
    low, high, learned = report["models"]
    assert [r["label"] for r in (low, high)] == ["jpeg:quality=10", "jpeg:quality=90"]
    assert low["family"] == high["family"] == "jpeg" and learned["family"] == "hyperprior"
    for r in report["models"]:
        assert set(r["per_task"]) == {"lift", "stack"}
        assert r["observations"] == 6
        for p in r["per_task"].values():
            assert p["observations"] == 3
            assert {"bpp", "psnr", "action_distortion", "chunk_mse"} <= set(p)
            # Area averaging to the policy's side can only shrink the error (Jensen), and
            # at the tiny policy's 16² of its frames it does shrink it.
            assert p["psnr_policy_input"] > p["psnr"]
        assert r["bpp"] == pytest.approx(np.mean([p["bpp"] for p in r["per_task"].values()]))
    for task in ("lift", "stack"):
        assert low["per_task"][task]["bpp"] < high["per_task"][task]["bpp"]
        assert low["per_task"][task]["psnr"] < high["per_task"][task]["psnr"]
    assert low["bpp"] < high["bpp"]
    # No decode-identity check or mask for a classical codec; the learned one keeps both.
    assert low["decode_mismatches"] is None and low["mask_ratio_per_camera"] is None
    assert learned["decode_mismatches"] == 0 and learned["codec"] == "hyperprior"
    assert max(learned["mask_ratio_per_camera"].values()) == 0.0
    assert (out / "rd.png").stat().st_size > 1000
    assert printed.count("\n    lift ") == 3 and "jpeg:quality=10" in printed


@pytest.mark.parametrize("argv, message", [
    ([], "at least one --codec"),
    (["--codec", "none"], "measured against"),
    (["--codec", "jpeg:quality"], "not key=value"),
    (["--codec", "jpeg:qualty=5"], "qualty"),
])
def test_settings_it_cannot_evaluate_are_error_lines(rd, capsys, argv, message):
    _, files, policy = rd
    assert main(["eval-codec", *argv, "--frames", *files, "--policy", str(policy),
                 "--max-demos", "1"]) == 2
    assert message in capsys.readouterr().err
