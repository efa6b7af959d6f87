"""The backbone trainer on a tiny recorded-layout file: checkpoints resume,
the shipped model loads from the zoo path and codes real bytes."""

import json

import numpy as np

from codec.baselines.synthetic import synthetic_frame
from codec.learned import HyperpriorDecoder, HyperpriorEncoder
from codec.train import BackboneTrainConfig, train_backbone
from codec.zoo import load
from sparc_stream.dataset import DemoWriter


def _demo_file(path, steps=12):
    frames = np.stack([synthetic_frame(64, 64, t=t) for t in range(steps)])
    with DemoWriter(path, {"env_name": "Lift"}) as w:
        w.add("lift", "pick up the red cube", {"agentview": frames, "sideview": frames[::-1]},
              np.zeros((steps, 9), np.float32), np.zeros((steps, 7), np.float32))


def test_backbone_training_resumes_and_ships(tmp_path):
    data = tmp_path / "demos.hdf5"
    _demo_file(data)
    cfg = BackboneTrainConfig(data=[str(data)], out=str(tmp_path / "run"), N=8, M=12, steps=6,
                              batch=4, frame_stride=1, val_frames=4, checkpoint_every=3, lr=1e-3)
    first = train_backbone(cfg)
    assert first["steps"] == 6 and [h["step"] for h in first["history"]] == [0, 3, 6]
    meta = json.loads((tmp_path / "run" / "last.json").read_text())
    assert meta["step"] == 6

    cfg.steps, cfg.resume, cfg.ship = 9, True, str(tmp_path / "zoo" / "bb.safetensors")
    second = train_backbone(cfg)
    assert second["steps"] == 9 and [h["step"] for h in second["history"]] == [0, 3, 6, 9]

    loaded = load(cfg.ship)
    assert loaded.manifest["trained"] and loaded.manifest["weights_hash"] == loaded.weights_hash
    curve = loaded.manifest["held_out_curve"]
    assert [c["step"] for c in curve] == [0, 3, 6, 9] and all("val_bpp" in c for c in curve)
    frame = HyperpriorEncoder(loaded).encode(synthetic_frame(64, 64))
    assert HyperpriorDecoder(loaded).decode(frame).shape == (64, 64, 3)


def test_sparc_init_keeps_the_trained_backbone(tmp_path):
    from codec.train import ship_sparc_from_backbone
    from codec.zoo import initial_model, save

    bb = initial_model("hyperprior")
    save(bb.model, tmp_path / "bb.safetensors", {"model_id": "hyperprior-test", "trained": True})
    ship_sparc_from_backbone(str(tmp_path / "bb.safetensors"), str(tmp_path / "sp.safetensors"))
    sp = load(str(tmp_path / "sp.safetensors"))
    assert sp.model.selector is not None and not sp.manifest["selector_trained"]
    for k, v in bb.model.backbone.state_dict().items():
        assert (sp.model.backbone.state_dict()[k] == v).all(), k


def test_training_can_start_from_a_zoo_backbone(tmp_path):
    import pytest

    from sparc_stream.config import ConfigError

    data = tmp_path / "demos.hdf5"
    _demo_file(data)
    base = dict(data=[str(data)], N=8, M=12, batch=4, frame_stride=1, val_frames=4,
                checkpoint_every=3)
    start = str(tmp_path / "zoo" / "start.safetensors")
    train_backbone(BackboneTrainConfig(out=str(tmp_path / "a"), steps=3, lr=1e-3, ship=start,
                                       **base))
    # lr 0: the fine-tune must leave exactly the weights it started from.
    cfg = BackboneTrainConfig(out=str(tmp_path / "b"), steps=2, lr=0.0, min_lr=0.0, init=start,
                              ship=str(tmp_path / "zoo" / "tuned.safetensors"), **base)
    train_backbone(cfg)
    tuned, first = load(cfg.ship), load(start)
    assert tuned.weights_hash == first.weights_hash
    assert tuned.manifest["init"] == {"model": start, "model_id": first.model_id,
                                      "weights_hash": first.weights_hash}
    assert tuned.model_id == f"{first.model_id}-ft2-l0.004"
    # Resumed without --init (a resume ignores it), it still names what it started from.
    cfg.steps, cfg.resume, cfg.init = 3, True, ""
    train_backbone(cfg)
    resumed = load(cfg.ship)
    assert resumed.manifest["init"]["weights_hash"] == first.weights_hash
    assert resumed.model_id == f"{first.model_id}-ft3-l0.004"
    curve = resumed.manifest["held_out_curve"]  # wall time adds up over the resume
    assert curve[-1]["wall_s"] >= curve[-2]["wall_s"] > 0
    assert resumed.manifest["wall_s"] >= curve[-1]["wall_s"]
    wider = BackboneTrainConfig(out=str(tmp_path / "c"), steps=1, init=start,
                                **{**base, "N": 16})
    with pytest.raises(ConfigError, match="does not fit N=16"):
        train_backbone(wider)


def test_distortion_at_the_policy_side_ignores_what_area_averaging_removes():
    import torch

    from codec.train import distortion

    x = torch.full((1, 3, 8, 8), 0.5)
    checker = (torch.arange(8)[:, None] + torch.arange(8)[None, :]) % 2 * 0.2 - 0.1
    x_hat = x + checker  # zero mean over every 2x2 block
    assert distortion(x_hat, x, size=4).item() < 1e-12
    assert abs(distortion(x_hat, x).item() - 0.01) < 1e-6
    assert abs(distortion(x_hat, x, size=4, full_res_weight=0.1).item() - 0.001) < 1e-6
    shifted = x + 0.1  # a change the policy does see costs the same at both sides
    assert abs(distortion(shifted, x, size=4).item() - distortion(shifted, x).item()) < 1e-6


def _bright_spot_features(frames):
    """A stand-in for the policy's eyes (the edge of the system, not what is tested):
    one token, where a 4x4 bright spot is and how bright it is."""
    import torch

    weight = frames.mean(1).flatten(1).softmax(-1) * 64
    ys, xs = torch.meshgrid(torch.arange(64.0), torch.arange(64.0), indexing="ij")
    pos = torch.stack([(weight * ys.flatten()).sum(-1), (weight * xs.flatten()).sum(-1)], -1)
    return torch.cat([pos, frames.amax((1, 2, 3))[:, None]], -1)[:, None]


def test_perception_error_sees_a_small_object_that_the_mse_barely_sees():
    import torch

    from codec.train import distortion, perception_error

    x = torch.full((2, 3, 64, 64), 0.3)
    x[:, :, 10:14, 40:44] = 1.0  # the "can": 16 of 4096 pixels
    gone = x.clone()
    gone[:, :, 10:14, 40:44] = 0.3
    noisy = (x + 0.08 * torch.randn_like(x)).clamp(0, 1)
    # The frame's MSE prefers losing the object to a little noise everywhere ...
    assert distortion(gone, x) < distortion(noisy, x)
    # ... the policy's view does not, and is blind to a perfect copy.
    assert perception_error(_bright_spot_features, gone, x) > \
        10 * perception_error(_bright_spot_features, noisy, x)
    assert perception_error(_bright_spot_features, x.clone(), x) == 0
    x_hat = gone.clone().requires_grad_(True)
    perception_error(_bright_spot_features, x_hat, x).backward()
    assert x_hat.grad.abs().sum() > 0


def test_policy_weight_needs_features_and_is_recorded(tmp_path):
    import pytest

    from sparc_stream.config import ConfigError

    data = tmp_path / "demos.hdf5"
    _demo_file(data)
    cfg = BackboneTrainConfig(data=[str(data)], out=str(tmp_path / "run"), N=8, M=12, steps=2,
                              batch=4, frame_stride=1, val_frames=4, checkpoint_every=1,
                              lr=1e-3, policy_weight=0.5,
                              ship=str(tmp_path / "zoo" / "p.safetensors"))
    with pytest.raises(ConfigError, match="--policy-weight"):
        train_backbone(cfg)
    result = train_backbone(cfg, _bright_spot_features, {"model_id": "eyes", "weights_hash": "e"})
    assert all("perception" in h for h in result["history"][1:])
    shipped = load(cfg.ship)
    assert shipped.manifest["policy"] == {"model_id": "eyes", "weights_hash": "e"}
    assert shipped.model_id.endswith("-l0.004-p0.5")
    assert all("val_perception" in c for c in shipped.manifest["held_out_curve"])
