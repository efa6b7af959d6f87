"""Decode a stream's frames in a fresh Python process with another torch thread count:
what both ends of a stream must agree on may not depend on either."""

from __future__ import annotations

import pathlib
import subprocess
import sys
import textwrap

import numpy as np
import torch

from sparc_stream.wire import pack


def decode_elsewhere(frames, tmp_path: pathlib.Path, model_code: str,
                     mask_ratio: float | None) -> list[np.ndarray]:
    """``model_code``: source that binds ``model`` (a LoadedModel) in the other process.
    Returns its decoded images; asserts it really ran with another thread count."""
    for i, f in enumerate(frames):
        (tmp_path / f"{i}.bin").write_bytes(pack(f))
    threads = 1 if torch.get_num_threads() > 1 else 3
    script = model_code + textwrap.dedent(f"""
        import numpy as np, torch, pathlib
        torch.set_num_threads({threads})
        from codec.learned import SparcDecoder
        from sparc_stream.wire import Frame, unpack
        dec = SparcDecoder(model, mask_ratio={mask_ratio!r})
        state = np.linspace(-1, 1, 9).astype(np.float32)
        for i in range({len(frames)}):
            f = unpack(pathlib.Path(r"{tmp_path}/{{}}.bin".format(i)).read_bytes(), expect=Frame)
            np.save(r"{tmp_path}/out{{}}.npy".format(i), dec.decode(f, state))
        print(torch.get_num_threads())
    """)
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    assert int(res.stdout.split()[-1]) == threads
    return [np.load(tmp_path / f"out{i}.npy") for i in range(len(frames))]
