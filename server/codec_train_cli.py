"""`sparc train codec --stage backbone|sparc-init|warmup|joint|temporal`: train the codec.

- ``backbone``: rate-distortion training of the hyperprior on recorded frames.
- ``sparc-init``: a SPARC zoo model from a trained backbone and a fixed-seed selector
  (``selector_trained: false``: it codes like its backbone).
- ``warmup``: SPARC phase 1, the decoder alone on the policy's action loss.
- ``joint``: SPARC phase 2, decoder + mask selector on action loss + λ · tilted rate.
- ``temporal``: the temporal prior (:mod:`codec.temporal`) of a frozen backbone, on
  the symbols the backbone and its SPARC points send; ``--ship`` writes the prior and
  the zoo entries that compose it with them (``temporal``, ``sparc-temporal-q*``).

The SPARC phases train through the policy, so this command lives with the
server (which may import both the codec and the policy); the training itself
is :mod:`codec.sparc_train`.

    sparc train codec --stage warmup --data data/demos_*.hdf5 --val-data data/heldout_*.hdf5 \\
        --steps 400 --out runs/sparc_warmup
    sparc train codec --stage joint --data data/demos_*.hdf5 --val-data data/heldout_*.hdf5 \\
        --init runs/sparc_warmup --lmbda 0.1 --steps 600 --out runs/sparc_l0.1 \\
        --ship runs/sparc_l0.1/ship.safetensors
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import pathlib

from sparc_stream.config import (
    ConfigError,
    add_dataclass_arguments,
    dataclass_from_args,
    expand_patterns,
)

log = logging.getLogger(__name__)


def _extra_fields(cls: type, *present: type) -> type:
    """``cls`` restricted to the fields the ``present`` classes lack (one flag per name)."""
    names = {f.name for c in present for f in dataclasses.fields(c)}
    keep = [(f.name, f.type, f) for f in dataclasses.fields(cls) if f.name not in names]
    return dataclasses.make_dataclass(f"{cls.__name__}Extra", keep)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from codec.sparc_train import SparcTrainConfig
    from codec.temporal_train import TemporalTrainConfig
    from codec.train import BackboneTrainConfig

    p.add_argument("--stage", choices=["backbone", "sparc-init", "warmup", "joint", "temporal"],
                   default="backbone",
                   help="backbone: rate-distortion training of the hyperprior; sparc-init: "
                        "trained backbone + initial selector -> --ship; warmup / joint: SPARC's "
                        "phases 1 and 2 through the policy (their defaults: "
                        "codec.sparc_train.SparcTrainConfig); temporal: the temporal prior "
                        "(codec.temporal_train.TemporalTrainConfig)")
    add_dataclass_arguments(p, BackboneTrainConfig)
    add_dataclass_arguments(p, _extra_fields(SparcTrainConfig, BackboneTrainConfig),
                            config_flag=False)
    add_dataclass_arguments(p, _extra_fields(TemporalTrainConfig, BackboneTrainConfig,
                                             SparcTrainConfig), config_flag=False)


def _stage_config(cls: type, args: argparse.Namespace, stage: str, allow: tuple = ()):
    """The stage's config from the flags; a flag the stage does not take is an error."""
    from codec.sparc_train import SparcTrainConfig
    from codec.train import BackboneTrainConfig

    mine = {f.name for f in dataclasses.fields(cls)}
    from codec.temporal_train import TemporalTrainConfig

    every = {f.name for c in (BackboneTrainConfig, SparcTrainConfig, TemporalTrainConfig)
             for f in dataclasses.fields(c)}
    stray = sorted(n for n in every - mine - set(allow)
                   if getattr(args, n, None) is not None)
    if stray:
        raise ConfigError(f"--stage {stage} takes no " + ", ".join(
            "--" + n.replace("_", "-") for n in stray))
    return dataclass_from_args(cls, args)


def _files(patterns: list[str], what: str) -> list[str]:
    files = [str(f) for f in expand_patterns(patterns)]
    missing = [f for f in files if not pathlib.Path(f).exists()]
    if not files or missing:
        raise ConfigError(f"{what}: no such demo file(s) {missing or patterns}; "
                          f"`sparc record` makes them")
    return files


def run_sparc(cfg, stage: str) -> dict:
    import torch

    from codec import latent_cache
    from codec.sparc_train import SparcTrainer
    from codec.zoo import load
    from server import DEFAULT_POLICY
    from server.policy import load_policy

    cfg.validate(stage)
    if not cfg.val_data:
        raise ConfigError("--val-data: give held-out demo files (e.g. `sparc record "
                          "--episodes 6 --seed-base 5000 --out 'data/heldout_{task}.hdf5'`)")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    base = load(cfg.backbone)
    if not base.manifest.get("trained", False):
        raise ConfigError(f"--backbone {cfg.backbone} is untrained; train one first")
    policy = load_policy(cfg.policy or DEFAULT_POLICY)
    files, val_files = _files(cfg.data, "--data"), _files(cfg.val_data, "--val-data")
    cache_dir = pathlib.Path(cfg.cache_dir)
    train = latent_cache.cached(base.model, base.weights_hash, files, cfg.stride, cache_dir)
    val = latent_cache.cached(base.model, base.weights_hash, val_files, cfg.stride, cache_dir)
    teacher = None
    if cfg.distill > 0:
        policy.eval()
        teacher = {id(c): latent_cache.teacher_features(
            c, policy.camera_features, f"{policy.weights_hash[:12]}-{c.meta['data_key']}",
            cache_dir) for c in (train, val)}
    trainer = SparcTrainer(cfg, stage, base, policy, train, val, teacher)
    final = trainer.run()
    result = {"stage": stage, "steps": trainer.step, "wall_s": round(trainer.wall_s, 1),
              "held_out_before": trainer.history[0]["val"], "held_out": final["val"]}
    if cfg.ship:
        result["weights_hash"] = trainer.ship(pathlib.Path(cfg.ship), train.meta["data_key"])
        result["shipped"] = cfg.ship
    return result


def run_temporal(cfg) -> dict:
    import torch

    from codec import temporal_train
    from codec.zoo import load, save_composed

    cfg.validate()
    if not cfg.val_data:
        raise ConfigError("--val-data: give held-out demo files")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    base = load(cfg.backbone)
    points = {name: load(name) for name in cfg.masks_from}
    for name, point in points.items():
        if point.model.selector is None:
            raise ConfigError(f"--masks-from {name}: has no mask selector")
        if point.manifest.get("backbone", {}).get("weights_hash") != base.weights_hash:
            raise ConfigError(f"--masks-from {name}: not trained on --backbone {cfg.backbone}")
    files, val_files = _files(cfg.data, "--data"), _files(cfg.val_data, "--val-data")
    cache_dir = pathlib.Path(cfg.cache_dir)
    train = temporal_train.cached(base, points, files, cfg.stride, cfg.spacing, cache_dir)
    val = temporal_train.cached(base, points, val_files, cfg.stride, cfg.spacing, cache_dir)
    trainer = temporal_train.TemporalTrainer(cfg, base, train, val)
    final = trainer.run()
    result = {"stage": "temporal", "steps": trainer.step, "wall_s": round(trainer.wall_s, 1),
              "held_out_before": trainer.history[0]["val"], "held_out": final["val"]}
    if cfg.ship:
        ship = pathlib.Path(cfg.ship)
        result["weights_hash"] = trainer.ship(ship, train.meta["data_key"])
        result["composed"] = {}
        for name in [cfg.backbone, *cfg.masks_from]:
            composed = temporal_name(name)
            result["composed"][composed] = save_composed(composed, name, ship.stem)
    return result


def _policy_perception(path: str):
    """The frozen policy's view of single frames, for the backbone's perception term,
    and what names it in the manifest."""
    import torch

    from server import DEFAULT_POLICY
    from server.policy import load_policy

    policy = load_policy(path or DEFAULT_POLICY).eval()
    for p in policy.parameters():
        p.requires_grad_(False)

    def features(frames: torch.Tensor) -> torch.Tensor:
        return policy.camera_features(frames[:, None])[:, 0]

    return features, {"model_id": policy.model_id, "weights_hash": policy.weights_hash}


def temporal_name(name: str) -> str:
    """The zoo name of ``name`` composed with the temporal prior: the backbone ladder's
    ``hyperprior[-qK]`` -> ``temporal[-qK]``, ``sparc-qK`` -> ``sparc-temporal-qK``, the
    perceptual ladder's ``perceptual-qK`` -> ``perceptual-temporal-qK``."""
    if name == "hyperprior" or name.startswith("hyperprior-q"):
        return name.replace("hyperprior", "temporal", 1)
    if name.startswith("perceptual-q"):
        return name.replace("perceptual-", "perceptual-temporal-", 1)
    return name.replace("sparc-", "sparc-temporal-", 1) if name.startswith("sparc-") \
        else f"{name}-temporal"


def run(args) -> int:
    from codec.sparc_train import SparcTrainConfig
    from codec.temporal_train import TemporalTrainConfig
    from codec.train import BackboneTrainConfig, ship_sparc_from_backbone, train_backbone

    if args.stage == "temporal":
        result = run_temporal(_stage_config(TemporalTrainConfig, args, args.stage))
        print(json.dumps(result, indent=2))
        return 0
    if args.stage in ("warmup", "joint"):
        result = run_sparc(_stage_config(SparcTrainConfig, args, args.stage), args.stage)
        print(json.dumps(result, indent=2))
        return 0
    cfg = _stage_config(BackboneTrainConfig, args, args.stage,
                        allow=("backbone",) if args.stage == "sparc-init" else ())
    if args.stage == "sparc-init":
        if not cfg.ship:
            raise ConfigError("--stage sparc-init needs --ship PATH")
        backbone = args.backbone or "hyperprior"
        print(ship_sparc_from_backbone(backbone, cfg.ship, cfg.seed or 0))
        return 0
    features, policy = _policy_perception(cfg.policy) if cfg.policy_weight > 0 or cfg.policy \
        else (None, None)
    result = train_backbone(cfg, features, policy)
    print(json.dumps({"steps": result["steps"], "held_out": result["val"]}, indent=2))
    return 0
