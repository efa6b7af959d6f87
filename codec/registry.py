"""Codecs by stable name: ``make_encoder("jpeg", quality=80)``."""

from __future__ import annotations

import importlib
from collections.abc import Callable

from codec.api import StreamDecoder, StreamEncoder, UnknownCodec

# name -> "module:EncoderClass:DecoderClass"; imported lazily (PyAV, torch are heavy).
CODECS: dict[str, str] = {}


def register(name: str, target: str) -> None:
    CODECS[name] = target


def _classes(name: str) -> tuple[Callable[..., StreamEncoder], Callable[..., StreamDecoder]]:
    if name not in CODECS:
        raise UnknownCodec(f"unknown codec {name!r}; available: {', '.join(sorted(CODECS))}")
    module, enc, dec = CODECS[name].split(":")
    mod = importlib.import_module(module)
    return getattr(mod, enc), getattr(mod, dec)


def make_encoder(name: str, **options) -> StreamEncoder:
    return _classes(name)[0](**options)


def make_decoder(name: str, **options) -> StreamDecoder:
    return _classes(name)[1](**options)


def available() -> list[str]:
    return sorted(CODECS)


# Modules that register the built-in codecs. They hold only `register(...)` calls
# (no PyAV, OpenCV or torch), so importing the registry stays cheap; they import
# this module back, which is safe because everything above is already defined.
BUILTIN_MODULES: tuple[str, ...] = ("codec.baselines",)
for _module in BUILTIN_MODULES:
    importlib.import_module(_module)


register("sparc", "codec.learned:SparcEncoder:SparcDecoder")
register("hyperprior", "codec.learned:HyperpriorEncoder:HyperpriorDecoder")
