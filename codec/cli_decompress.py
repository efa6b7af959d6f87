"""`sparc decompress IN.bin OUT.png`: decode a file written by `sparc compress`.

The decoder comes from the frame header's codec name; options (``-o k=v``) go to
it as keyword arguments. A learned codec's decoder refuses a file whose model or
weights differ from its own (``ModelMismatch``).
"""

from __future__ import annotations

import argparse
import logging
import pathlib
import sys

import numpy as np

from codec.api import CodecError
from codec.cli_compress import add_option_argument, bpp, make_with_options, parse_options
from codec.registry import make_decoder
from sparc_stream.wire import Frame, WireError, unpack

logger = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_option_argument(parser, "decoder")
    parser.add_argument("input", type=pathlib.Path, help="file written by `sparc compress`")
    parser.add_argument("output", type=pathlib.Path,
                        help="image file to write; the extension picks the format (use .png)")


def write_rgb(path: pathlib.Path, rgb: np.ndarray) -> None:
    import cv2  # only here: `sparc --help` should not pay for OpenCV

    try:
        ok = cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    except cv2.error as e:  # raised for an extension OpenCV has no writer for
        raise CodecError(f"{path}: cannot write this image format: {e}") from e
    if not ok:
        raise CodecError(f"{path}: OpenCV could not write the image")


def decompress(src: pathlib.Path, dst: pathlib.Path,
               options: dict[str, object]) -> tuple[Frame, np.ndarray]:
    frame = unpack(src.read_bytes(), expect=Frame)
    decoder = make_with_options(make_decoder, frame.codec, options)
    rgb = decoder.decode(frame)
    write_rgb(dst, rgb)
    return frame, rgb


def run(args: argparse.Namespace) -> int:
    try:
        frame, _ = decompress(args.input, args.output, parse_options(args.option))
    except (CodecError, WireError, OSError) as e:
        print(f"sparc decompress: error: {e}", file=sys.stderr)
        return 2
    model = f" model {frame.model!r}" if frame.model else ""
    print(f"{frame.codec}{model} {frame.height}x{frame.width}: payload {len(frame.payload)} B "
          f"({bpp(len(frame.payload), frame):.4f} bpp) -> {args.output}")
    return 0
