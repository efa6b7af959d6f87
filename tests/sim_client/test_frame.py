"""`sparc frame`: one rendered camera frame, written the right way round (RGB, not BGR)."""

import numpy as np
import pytest

pytest.importorskip("robosuite")  # conftest.py set MUJOCO_GL and NUMBA_DISABLE_JIT first

import cv2  # noqa: E402

from sparc_stream.cli import main  # noqa: E402

pytestmark = pytest.mark.sim


def test_sparc_frame_writes_the_agentview_frame_then_compresses(tmp_path, capsys):
    out = tmp_path / "frame.png"
    assert main(["frame", "--task", "lift", "--camera", "agentview", "--size", "64",
                 "--out", str(out)]) == 0
    bgr = cv2.imread(str(out), cv2.IMREAD_COLOR)
    assert bgr.shape == (64, 64, 3)
    r, g, b = (bgr[..., k].astype(int) for k in (2, 1, 0))
    red = (r > 90) & (r > 2 * g) & (r > 2 * b)
    assert red.sum() > 3, "the red Lift cube is not in view (channels swapped?)"
    # The README's next step works on it as written.
    assert main(["compress", "--codec", "jpeg", str(out), str(tmp_path / "frame.bin")]) == 0
    assert main(["decompress", str(tmp_path / "frame.bin"), str(tmp_path / "d.png")]) == 0
    assert np.abs(cv2.imread(str(tmp_path / "d.png")).astype(int) - bgr).mean() < 20


def test_sparc_frame_refuses_an_unknown_task(tmp_path, capsys):
    assert main(["frame", "--task", "fold_laundry", "--out", str(tmp_path / "f.png")]) == 2
    assert "fold_laundry" in capsys.readouterr().err
