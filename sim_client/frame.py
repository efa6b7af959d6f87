"""`sparc frame`: render one camera frame of a task to an image file.

    sparc frame --task lift --camera agentview --out frame.png

The frame is what the robot would send at the first step of episode ``--seed``
(the same render path as `sparc sim` and `sparc eval`, so the same pixels a codec
sees in the demo): a sample input for `sparc compress` on a fresh clone.
"""

from __future__ import annotations

import argparse
import logging
import pathlib

from sparc_stream.config import ConfigError
from sparc_stream.types import CAMERAS

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--task", default="lift", help="lift, stack or pickplacecan")
    parser.add_argument("--camera", default="agentview", choices=CAMERAS, help="which camera")
    parser.add_argument("--seed", type=int, default=42, help="episode seed (object placement)")
    parser.add_argument("--size", type=int, default=128, help="frame side in pixels")
    parser.add_argument("--out", type=pathlib.Path, required=True,
                        help="image file to write (any format OpenCV writes: .png, .jpg, ...)")


def run(args: argparse.Namespace) -> int:
    import cv2

    from sim_client.envs import TASKS, SimError, make_env

    if args.task not in TASKS:
        raise ConfigError(f"--task {args.task!r} is not one of {sorted(TASKS)}")
    try:
        env = make_env(args.task, image_size=args.size, seed=args.seed)
    except SimError as e:
        raise ConfigError(str(e)) from e
    try:
        image = env.render_camera(args.camera)
    finally:
        env.close()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    # cv2 writes BGR; the sim renders RGB.
    if not cv2.imwrite(str(args.out), image[..., ::-1]):
        raise ConfigError(f"could not write {args.out} (is the suffix an image format?)")
    print(f"wrote {args.out}: {args.task} seed {args.seed}, {args.camera}, "
          f"{image.shape[1]}x{image.shape[0]}")
    return 0
