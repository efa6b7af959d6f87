"""`sparc train codec --stage backbone|sparc-init`: train the learned codec (see codec.train).

- ``backbone``: rate-distortion training of the hyperprior on recorded frames.
- ``sparc-init``: a SPARC zoo model from a trained backbone and a fixed-seed selector
  (what `--codec sparc` loads until the SPARC phases train the selector).
"""

from __future__ import annotations

import argparse
import json

from sparc_stream.config import add_dataclass_arguments, dataclass_from_args


def add_arguments(p: argparse.ArgumentParser) -> None:
    from codec.train import BackboneTrainConfig

    p.add_argument("--stage", choices=["backbone", "sparc-init"], default="backbone",
                   help="backbone: rate-distortion training of the hyperprior on recorded "
                        "frames; sparc-init: trained backbone + initial selector -> --ship")
    p.add_argument("--backbone", default="hyperprior",
                   help="sparc-init: zoo name or .safetensors path of the trained backbone")
    add_dataclass_arguments(p, BackboneTrainConfig)


def run(args) -> int:
    from codec.train import BackboneTrainConfig, ship_sparc_from_backbone, train_backbone

    if args.stage == "sparc-init":
        if not args.ship:
            raise SystemExit("sparc train codec --stage sparc-init needs --ship PATH")
        print(ship_sparc_from_backbone(args.backbone, args.ship, args.seed or 0))
        return 0
    cfg = dataclass_from_args(BackboneTrainConfig, args)
    result = train_backbone(cfg)
    print(json.dumps({"steps": result["steps"], "held_out": result["val"]}, indent=2))
    return 0
