"""Where a learned codec's bits go, per latent position: what an operator looks at.

After decoding a frame, a learned stream decoder holds the frame's coding state
(``last_state``: the scale index and the mask of every entry of y) and its decoded
symbols (``last_symbols``, round(y - mu)). The entropy coder charges each kept
symbol -log2 of its likelihood under the quantized Gaussian of its scale and, with
a temporal prior, its offset (ANS
comes within a fraction of a percent of it), so those bits, summed over the
latent channels, are where the y bytes of the frame went; z is not included.
Classical codecs hold no such state: :func:`bits_and_mask` returns None.
"""

from __future__ import annotations

import numpy as np
import torch


def coded_bits(decoder) -> np.ndarray | None:
    """(M, h, w) bits spent on each entry of y in the decoder's last frame (0 where masked)."""
    state, symbols = getattr(decoder, "last_state", None), getattr(decoder, "last_symbols", None)
    if state is None or symbols is None:
        return None
    gc = decoder.model.backbone.gaussian_conditional
    stds = torch.from_numpy(gc.scale_table.numpy()[np.asarray(state.indexes, np.int64)])
    s = torch.from_numpy(np.asarray(symbols, np.float64))
    with torch.no_grad():
        means = (torch.zeros_like(s) if state.offsets is None
                 else torch.from_numpy(np.asarray(state.offsets, np.float64)))
        bits = -torch.log2(gc.likelihood(s, stds, means)).numpy()
    return bits * np.asarray(state.mask, bool)


def bits_and_mask(decoder, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray] | None:
    """Bits per latent position (summed over channels) and the fraction of channels kept,
    both upsampled to the frame's ``shape``; None for a decoder without a coding state."""
    bits = coded_bits(decoder)
    if bits is None:
        return None
    per_position = bits.sum(axis=0)
    fy, fx = shape[0] // per_position.shape[0], shape[1] // per_position.shape[1]
    up = lambda a: np.kron(a, np.ones((fy, fx)))  # noqa: E731
    return up(per_position), up(np.asarray(decoder.last_state.mask, bool).mean(axis=0))


def is_learned(decoder) -> bool:
    """Whether ``decoder`` can say where its bits went (a learned stream decoder)."""
    return hasattr(decoder, "last_symbols")
