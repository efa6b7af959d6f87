"""`sparc compress --codec NAME [-o k=v ...] IN.png OUT.bin`: one image, any registered codec.

The output file is exactly one wire ``Frame`` (``sparc_stream.wire.pack``); its
header names the codec and model, so `sparc decompress` needs nothing else.
Options go to the codec's encoder as keyword arguments (``-o quality=30``).
"""

from __future__ import annotations

import argparse
import logging
import pathlib
import sys

import numpy as np

from codec.api import CodecError
from codec.registry import available, make_encoder
from sparc_stream.wire import Frame, WireError, pack

logger = logging.getLogger(__name__)


def parse_options(items: list[str] | None) -> dict[str, object]:
    """``["quality=30", "preset=fast"]`` -> ``{"quality": 30, "preset": "fast"}``.

    Values become int, float or bool where they read as one, else stay strings.
    """
    options: dict[str, object] = {}
    for item in items or []:
        key, sep, text = item.partition("=")
        if not sep or not key.isidentifier():
            raise CodecError(f"option {item!r} is not of the form key=value")
        options[key] = _value(text)
    return options


def _value(text: str) -> object:
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            continue
    return text


def add_option_argument(parser: argparse.ArgumentParser, role: str) -> None:
    parser.add_argument("-o", "--option", action="append", metavar="KEY=VALUE",
                        help=f"keyword argument for the {role}, repeatable "
                             "(e.g. -o quality=30, -o crf=35 -o gop=10)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--codec", required=True,
                        help=f"registered codec name: {', '.join(available())}")
    add_option_argument(parser, "encoder")
    parser.add_argument("input", type=pathlib.Path, help="image file OpenCV can read (PNG, ...)")
    parser.add_argument("output", type=pathlib.Path, help="file to write the encoded frame to")


def read_rgb(path: pathlib.Path) -> np.ndarray:
    import cv2  # only here: `sparc --help` should not pay for OpenCV

    # IMREAD_COLOR gives 8-bit 3-channel BGR whatever the file holds (grey, alpha, 16-bit).
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise CodecError(f"{path}: not a readable image")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def make_with_options(factory, name: str, options: dict[str, object]):
    """Build a codec object; unknown or misspelt options name the codec in the error."""
    try:
        return factory(name, **options)
    except TypeError as e:
        raise CodecError(f"codec {name!r} does not take options {sorted(options)}: {e}") from e


def bpp(nbytes: int, frame: Frame) -> float:
    return nbytes * 8 / (frame.height * frame.width)


def compress(codec: str, options: dict[str, object], src: pathlib.Path,
             dst: pathlib.Path) -> Frame:
    encoder = make_with_options(make_encoder, codec, options)
    frame = encoder.encode(read_rgb(src))
    dst.write_bytes(pack(frame))
    return frame


def run(args: argparse.Namespace) -> int:
    try:
        frame = compress(args.codec, parse_options(args.option), args.input, args.output)
    except (CodecError, WireError, OSError) as e:
        print(f"sparc compress: error: {e}", file=sys.stderr)
        return 2
    size = args.output.stat().st_size
    print(f"{frame.codec} {frame.height}x{frame.width}: payload {len(frame.payload)} B "
          f"({bpp(len(frame.payload), frame):.4f} bpp), latent {frame.latent_bytes} B "
          f"({bpp(frame.latent_bytes, frame):.4f} bpp), file {size} B "
          f"({bpp(size, frame):.4f} bpp) -> {args.output}")
    return 0
