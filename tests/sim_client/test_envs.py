"""The robosuite envs: construction, cameras, orientation, render on demand, experts."""

import numpy as np
import pytest

pytest.importorskip("robosuite")  # conftest.py set MUJOCO_GL and NUMBA_DISABLE_JIT first

from sim_client.envs import TASKS, SimError, fast_render_xml, make_env  # noqa: E402
from sim_client.experts import Expert, run_episode  # noqa: E402
from sparc_stream.types import CAMERAS, STATE_DIM  # noqa: E402

pytestmark = pytest.mark.sim

SIZE = 64  # small renders keep the default run fast; orientation does not depend on size


@pytest.fixture(scope="module")
def lift():
    env = make_env("lift", image_size=SIZE, seed=0)
    yield env
    env.close()


def project(env, camera, point):
    """(row, col) of a world point in an opencv-convention image (row 0 at the top)."""
    model, data = env.env.sim.model, env.env.sim.data
    i = model.camera_name2id(camera)
    rot = np.asarray(data.cam_xmat[i]).reshape(3, 3)  # columns: right, up, backwards
    x, y, z = rot.T @ (np.asarray(point) - data.cam_xpos[i])
    f = env.image_size / 2 / np.tan(np.radians(model.cam_fovy[i]) / 2)
    return env.image_size / 2 - f * y / -z, env.image_size / 2 + f * x / -z


def red_centroid(img):
    r, g, b = (img[..., k].astype(int) for k in range(3))
    rows, cols = np.nonzero((r > 90) & (r > 2 * g) & (r > 2 * b))
    assert len(rows) > 3, "no red cube pixels in view"
    return rows.mean(), cols.mean()


@pytest.mark.parametrize("task", sorted(TASKS))
def test_every_task_builds_with_three_cameras(task):
    env = make_env(task, render=False, seed=0)
    try:
        assert set(CAMERAS) <= set(env.env.sim.model.camera_names)
        assert env.horizon > 0 and env.instruction
        obs = env.observe(with_images=False)
        assert obs.state.shape == (STATE_DIM,) and obs.state.dtype == np.float32
        assert obs.task == task and obs.instruction == TASKS[task].instruction
        with pytest.raises(SimError, match="render=False"):
            env.observe(with_images=True)
    finally:
        env.close()


def test_observation_shapes(lift):
    lift.reset(3)
    obs = lift.observe()
    assert list(obs.images) == list(CAMERAS)
    for img in obs.images.values():
        assert img.shape == (SIZE, SIZE, 3) and img.dtype == np.uint8
        assert img.std() > 5  # a rendered scene, not a blank buffer


def test_images_are_the_right_way_up(lift):
    """The red cube appears where the camera geometry puts it; flipped, it would not."""
    lift.reset(7)
    cube = lift.body_pose("cube_main")[0]
    obs = lift.observe()
    for cam in CAMERAS:
        row, col = project(lift, cam, cube)
        got_row, got_col = red_centroid(obs.images[cam])
        assert abs(got_row - row) < SIZE * 0.06 and abs(got_col - col) < SIZE * 0.06, cam
    # The test has teeth: in the side view the cube sits far from the middle row,
    # so an upside-down image would put it well away from the projection.
    row, _ = project(lift, "sideview", cube)
    assert abs((SIZE - 1 - row) - row) > SIZE * 0.2


@pytest.mark.slow  # builds a second robosuite env (~10 s); the projection test runs by default
def test_renders_match_robosuite_camera_observations(lift):
    import robosuite

    ref = robosuite.make(
        "Lift", robots="Panda",
        controller_configs=robosuite.load_composite_controller_config(controller="BASIC",
                                                                      robot="Panda"),
        has_renderer=False, has_offscreen_renderer=True, use_camera_obs=True,
        camera_names=list(CAMERAS), camera_heights=SIZE, camera_widths=SIZE,
        control_freq=20, ignore_done=True, renderer="mujoco")
    try:
        ref.set_xml_processor(fast_render_xml)
        ref.reset()
        lift.reset(5)
        ref.sim.set_state_from_flattened(lift.sim_state())
        ref.sim.forward()
        theirs = ref._get_observations(force_update=True)
        ours = lift.observe()
        for cam in CAMERAS:
            diff = np.abs(ours.images[cam].astype(int) - theirs[f"{cam}_image"].astype(int))
            # The two models draw their own cube size, so allow a few differing pixels.
            assert diff.mean() < 1.0, cam
    finally:
        ref.close()


def test_cameras_render_only_on_demand(lift):
    lift.reset(1)
    assert lift.observe(with_images=False).images == {}
    # No camera observables in robosuite: stepping never renders.
    assert not [k for k in lift.env.observation_names if k.endswith("_image")]


def test_reset_follows_the_seed(lift):
    lift.reset(11)
    a = lift.body_pose("cube_main")[0]
    lift.step(np.zeros(7))
    lift.reset(11)
    np.testing.assert_allclose(lift.body_pose("cube_main")[0], a)
    assert lift.steps == 0
    lift.reset(12)
    assert np.abs(lift.body_pose("cube_main")[0] - a).max() > 1e-4


def test_bad_actions_and_tasks_are_rejected(lift):
    with pytest.raises(SimError, match="shape"):
        lift.step(np.zeros(6))
    with pytest.raises(SimError, match="non-finite"):
        lift.step(np.full(7, np.nan))
    with pytest.raises(SimError, match="unknown task"):
        make_env("juggle")


def test_lift_expert_succeeds(lift):
    ep = run_episode(lift, Expert("lift", 1000), 1000)
    assert ep.success and ep.steps < lift.horizon
    assert lift.success()


def test_a_delayed_expert_applies_each_action_delay_steps_late(lift):
    now = run_episode(lift, Expert("lift", 1000), 1000, record=True, with_images=False)
    late = run_episode(lift, Expert("lift", 1000), 1000, record=True, with_images=False,
                       delay=3)
    still = np.zeros(7)
    still[6] = -1.0
    for action in late.actions[:3]:  # nothing has arrived yet: stand still, gripper open
        np.testing.assert_array_equal(action, still)
    # The first action computed (from the reset state) is applied three steps later.
    np.testing.assert_allclose(late.actions[3], now.actions[0], atol=1e-6)
    with pytest.raises(SimError, match="delay"):
        run_episode(lift, Expert("lift", 1000), 1000, delay=-1)


def test_the_gain_scales_the_experts_orientation_steering(lift):
    lift.reset(1000)
    full, half = Expert("lift", 1000), Expert("lift", 1000, gain=0.5)
    full.reset(lift)
    half.reset(lift)
    a, b = full.act(lift), half.act(lift)
    assert np.all(np.abs(a[3:6]) < 1) and np.any(a[3:6] != 0)  # not clipped, not zero
    np.testing.assert_allclose(b[3:6], 0.5 * a[3:6], rtol=1e-6)
    assert half.gain == pytest.approx(0.5 * full.gain)  # the same seed's speed noise
    with pytest.raises(SimError, match="gain"):
        Expert("lift", 1000, gain=0)


def test_building_an_env_does_not_warn_about_parts_a_panda_lacks(caplog):
    with caplog.at_level("WARNING", logger="robosuite_logs"):
        make_env("lift", image_size=16, seed=0, render=False).close()
    assert not [r for r in caplog.records if "does not have this component" in r.getMessage()]
