"""robomimic-layout HDF5: our writer and reader, and datasets from elsewhere (no sim)."""

import json

import h5py
import numpy as np
import pytest

from sparc_stream.dataset import (
    DatasetError,
    DemoWriter,
    instruction_for,
    iter_demos,
    read_demos,
    read_env_args,
)
from sparc_stream.types import CAMERAS, STATE_DIM, STATE_KEYS

ENV_ARGS = {"env_name": "Lift", "type": 1, "cameras": list(CAMERAS), "image_size": 16}


def fake_demo(rng, T, size=16, cameras=CAMERAS):
    return {
        "images": {c: rng.integers(0, 256, (T, size, size, 3), dtype=np.uint8) for c in cameras},
        "state": rng.normal(size=(T, STATE_DIM)).astype(np.float32),
        "actions": rng.uniform(-1, 1, (T, 7)).astype(np.float32),
        "rewards": (np.arange(T) == T - 1).astype(np.float32),
    }


@pytest.mark.parametrize("compression", ["gzip", "lzf", None])
def test_round_trip(tmp_path, compression):
    rng = np.random.default_rng(0)
    demos = [fake_demo(rng, 5), fake_demo(rng, 3)]
    path = tmp_path / "d.hdf5"
    with DemoWriter(path, ENV_ARGS, compression=compression) as w:
        for i, d in enumerate(demos):
            w.add("lift", "pick up the red cube", seed=1000 + i, **d)
    back = read_demos(path)
    assert [len(d) for d in back] == [5, 3]
    for d, orig in zip(back, demos, strict=True):
        assert d.task == "lift" and d.instruction == "pick up the red cube"
        assert list(d.images) == list(CAMERAS)
        for c in CAMERAS:
            np.testing.assert_array_equal(d.images[c], orig["images"][c])
        np.testing.assert_array_equal(d.state, orig["state"])
        np.testing.assert_array_equal(d.actions, orig["actions"])
        np.testing.assert_array_equal(d.rewards, orig["rewards"])
    assert [d.seed for d in back] == [1000, 1001]
    assert read_env_args(path) == ENV_ARGS
    with h5py.File(path) as f:  # the robomimic layout itself, as other tools read it
        assert f["data"].attrs["total"] == 8
        g = f["data/demo_1"]
        assert g.attrs["num_samples"] == 3
        assert list(g["dones"][()]) == [0, 0, 1]
        assert g["obs/robot0_eef_quat"].shape == (3, 4)
        assert g["obs/agentview_image"].dtype == np.uint8


def test_camera_subset_and_state_only(tmp_path):
    rng = np.random.default_rng(1)
    path = tmp_path / "d.hdf5"
    with DemoWriter(path, ENV_ARGS) as w:
        w.add("lift", "x", **fake_demo(rng, 4))
    (d,) = read_demos(path, cameras=["sideview", "agentview"])
    assert list(d.images) == ["sideview", "agentview"]
    (d,) = read_demos(path, load_images=False)
    assert d.images == {} and d.state.shape == (4, STATE_DIM)


def test_writer_rejects_inconsistent_lengths_and_bad_images(tmp_path):
    rng = np.random.default_rng(2)
    with DemoWriter(tmp_path / "d.hdf5", ENV_ARGS) as w:
        d = fake_demo(rng, 4)
        d["state"] = d["state"][:3]
        with pytest.raises(DatasetError, match="steps"):
            w.add("lift", "x", **d)
        d = fake_demo(rng, 4)
        d["images"]["agentview"] = d["images"]["agentview"].astype(np.float32)
        with pytest.raises(DatasetError, match="uint8"):
            w.add("lift", "x", **d)
        with pytest.raises(DatasetError, match="actions"):
            w.add("lift", "x", **{**fake_demo(rng, 4), "actions": np.zeros((4, 6))})


def write_robomimic_like(path, rng, T=4):
    """A dataset as robomimic ships them: no task/instruction, two cameras, 84x84."""
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": "NutAssemblySquare", "type": 1})
        data.attrs["total"] = T
        g = data.create_group("demo_0")
        g.attrs["num_samples"] = T
        g.create_dataset("actions", data=rng.uniform(-1, 1, (T, 7)))
        obs = g.create_group("obs")
        for c in ("agentview", "robot0_eye_in_hand"):
            obs.create_dataset(f"{c}_image", data=rng.integers(0, 256, (T, 84, 84, 3),
                                                                 dtype=np.uint8))
        for k, n in zip(STATE_KEYS, (3, 4, 2), strict=True):
            obs.create_dataset(k, data=rng.normal(size=(T, n)))
        obs.create_dataset("object", data=rng.normal(size=(T, 14)))


def test_reads_robomimic_dataset_without_our_attributes(tmp_path):
    path = tmp_path / "square.hdf5"
    write_robomimic_like(path, np.random.default_rng(3))
    (d,) = read_demos(path)
    assert d.task == "nutassemblysquare"
    assert d.instruction == "complete the nut assembly square task"
    assert list(d.images) == ["agentview", "robot0_eye_in_hand"]  # no side camera there
    assert d.images["agentview"].shape == (4, 84, 84, 3)
    assert d.state.dtype == np.float32 and d.rewards is None
    # Asking for a camera the file lacks gives only those present.
    (d,) = read_demos(path, cameras=CAMERAS)
    assert list(d.images) == ["agentview", "robot0_eye_in_hand"]


def test_known_env_names_get_our_instructions():
    assert instruction_for("PickPlaceCan") == ("pickplacecan",
                                               "pick up the can and place it in the other bin")


def test_clear_errors_for_files_not_in_the_layout(tmp_path):
    not_hdf5 = tmp_path / "x.hdf5"
    not_hdf5.write_bytes(b"this is not hdf5")
    with pytest.raises(DatasetError, match="not an HDF5 file"):
        read_demos(not_hdf5)
    with pytest.raises(DatasetError, match="no such file"):
        read_demos(tmp_path / "missing.hdf5")
    no_data = tmp_path / "nodata.hdf5"
    with h5py.File(no_data, "w") as f:
        f.create_group("something")
    with pytest.raises(DatasetError, match="no 'data' group"):
        read_demos(no_data)
    no_state = tmp_path / "nostate.hdf5"
    with h5py.File(no_state, "w") as f:
        g = f.create_group("data/demo_0")
        g.create_dataset("actions", data=np.zeros((2, 7)))
        g.create_group("obs").create_dataset("robot0_eef_pos", data=np.zeros((2, 3)))
    with pytest.raises(DatasetError, match="lacks state keys"):
        next(iter_demos(no_state))
    empty = tmp_path / "empty.hdf5"
    with h5py.File(empty, "w") as f:
        f.create_group("data")
    with pytest.raises(DatasetError, match="no demo_"):
        read_demos(empty)


def test_merge_parts_orders_demos_by_seed(tmp_path):
    rng = np.random.default_rng(4)
    parts = [tmp_path / "a.hdf5", tmp_path / "b.hdf5"]
    seeds = [[1000, 1002], [1001]]
    lengths = {1000: 3, 1001: 5, 1002: 2}
    for part, part_seeds in zip(parts, seeds, strict=True):
        with DemoWriter(part, ENV_ARGS) as w:
            for s in part_seeds:
                w.add("lift", "x", seed=s, **fake_demo(rng, lengths[s]))
    out = tmp_path / "all.hdf5"
    with DemoWriter(out, ENV_ARGS) as w:
        assert w.add_from(parts) == 3
    back = read_demos(out)
    assert [d.seed for d in back] == [1000, 1001, 1002]
    assert [len(d) for d in back] == [3, 5, 2]
    assert [d.name for d in back] == ["demo_0", "demo_1", "demo_2"]
    with h5py.File(out) as f:
        assert f["data"].attrs["total"] == 10
        assert f["data/demo_1/obs/agentview_image"].compression == "gzip"
