"""A deterministic compute path for whatever both ends of a stream must agree on.

The decoder must derive bit-identical scale indices and masks from the decoded
hyper-latent, or it decodes garbage silently (CompressAI issue 279). Floating-point
results of a CPU convolution can depend on the thread count and on the kernel
oneDNN picks, so the hyper-synthesis, the scale-index computation, the mask
selector and the synthesis run single-threaded with oneDNN off, as MS-ILLM pins
them to the CPU. The frame header's checksum catches whatever still differs.
"""

from __future__ import annotations

import contextlib
import threading
import warnings

import torch

_lock = threading.RLock()


@contextlib.contextmanager
def deterministic():
    with _lock:
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            with warnings.catch_warnings():
                # Toggling oneDNN warns about Intel-GPU TF32, irrelevant on the CPU.
                warnings.filterwarnings("ignore", message="TF32 acceleration")
                with torch.backends.mkldnn.flags(enabled=False), torch.no_grad():
                    yield
        finally:
            torch.set_num_threads(threads)
