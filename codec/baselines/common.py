"""Pieces every baseline codec shares: option checks, frame building, timing."""

from __future__ import annotations

import time

from codec.api import CodecError
from sparc_stream.wire import Frame


class BadOption(CodecError):
    """A codec option (quality, rate, GOP, ...) is out of range or of the wrong type."""


def int_option(codec: str, name: str, value: object, lo: int, hi: int) -> int:
    """Return ``value`` as an int in [lo, hi], or raise :class:`BadOption` naming it."""
    # bool is an int subclass; `quality=True` is a typo, not quality 1.
    if isinstance(value, bool) or not isinstance(value, int):
        raise BadOption(f"{codec}: option {name}={value!r} must be an integer in [{lo}, {hi}]")
    if not lo <= value <= hi:
        raise BadOption(f"{codec}: option {name}={value} is outside [{lo}, {hi}]")
    return value


def ms_since(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3


def classical_frame(codec: str, height: int, width: int, seq: int, refresh: bool,
                    depends_on: tuple[int, ...], payload: bytes,
                    timings: dict[str, float], state_checksum: int = 0) -> Frame:
    """A frame of a classical codec: no model, no weights; stateless codecs have no checksum.

    The payload is all of the codec's bitstream, so it also is the "latent" byte count.
    """
    return Frame(codec=codec, model="", weights_hash="", height=height, width=width, seq=seq,
                 refresh=refresh, depends_on=depends_on, state_checksum=state_checksum,
                 payload=payload,
                 latent_bytes=len(payload), timings=timings)
