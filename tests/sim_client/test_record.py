"""`sparc record` and `sparc experts`, end to end on Lift (its expert needs ~40 steps)."""

import json

import numpy as np
import pytest

pytest.importorskip("robosuite")  # conftest.py set MUJOCO_GL and NUMBA_DISABLE_JIT first

from sim_client.expert_eval import format_table, wilson  # noqa: E402
from sparc_stream.cli import main  # noqa: E402
from sparc_stream.dataset import read_demos, read_env_args  # noqa: E402
from sparc_stream.types import CAMERAS  # noqa: E402


@pytest.mark.sim
def test_record_writes_successful_lift_demos(tmp_path, capsys):
    out = tmp_path / "lift.hdf5"
    assert main(["record", "--task", "lift", "--episodes", "1", "--out", str(out),
                 "--image-size", "32", "--seed-base", "1000"]) == 0
    assert "kept 1 demos" in capsys.readouterr().out
    (demo,) = read_demos(out)
    T = len(demo)
    assert demo.task == "lift" and demo.instruction == "pick up the red cube"
    assert list(demo.images) == list(CAMERAS)
    assert all(im.shape == (T, 32, 32, 3) for im in demo.images.values())
    assert np.abs(demo.actions).max() <= 1.0
    assert demo.rewards[-1] > 0 and demo.seed == 1000  # recorded until the cube was up
    # The gripper opens to approach, then closes on the cube (gripper qpos in the state).
    fingers = demo.state[:, 7] - demo.state[:, 8]
    assert fingers.max() > fingers[-1] + 0.01
    args = read_env_args(out)
    assert args["env_name"] == "Lift" and args["image_size"] == 32


@pytest.mark.slow  # another env build; the lift expert itself is tested in test_envs.py
def test_experts_command_reports_success(tmp_path, capsys):
    path = tmp_path / "experts.json"
    assert main(["experts", "--task", "lift", "--episodes", "2", "--json", str(path)]) == 0
    (r,) = json.loads(path.read_text())["results"]
    assert r["task"] == "lift" and r["episodes"] == 2 and r["successes"] == 2
    assert "lift" in capsys.readouterr().out


def test_wilson_interval():
    lo, hi = wilson(45, 50)
    assert 0.78 < lo < 0.79 and 0.95 < hi < 0.96  # 90 % of 50: [0.786, 0.957]
    assert wilson(0, 10)[0] == 0.0 and wilson(10, 10)[1] == 1.0


def test_table_lists_each_task():
    rows = [{"task": t, "episodes": 50, "successes": s, "success_rate": s / 50,
             "wilson95": list(wilson(s, 50)), "mean_steps": 40.0, "max_steps": 50,
             "steps_per_s": 70.0} for t, s in [("lift", 50), ("stack", 47)]]
    table = format_table(rows)
    assert "lift" in table and "47/50" in table and "94%" in table
