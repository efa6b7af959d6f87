"""`sparc train codec --stage backbone`: train the learned codec (see codec.train)."""

from __future__ import annotations

import argparse
import json

from sparc_stream.config import add_dataclass_arguments, dataclass_from_args


def add_arguments(p: argparse.ArgumentParser) -> None:
    from codec.train import BackboneTrainConfig

    p.add_argument("--stage", choices=["backbone"], default="backbone",
                   help="backbone: rate-distortion training of the hyperprior on recorded frames")
    add_dataclass_arguments(p, BackboneTrainConfig)


def run(args) -> int:
    from codec.train import BackboneTrainConfig, train_backbone

    cfg = dataclass_from_args(BackboneTrainConfig, args)
    result = train_backbone(cfg)
    print(json.dumps({"steps": result["steps"], "held_out": result["val"]}, indent=2))
    return 0
