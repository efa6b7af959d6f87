import numpy as np
import pytest

from sim_client.action_queue import ActionQueue


def chunk(value, n=4, dims=2):
    return np.full((n, dims), value, np.float32)


def test_executes_in_order_and_counts_stalls():
    q = ActionQueue(chunk_size=4)
    assert q.pop() is None and q.stalls == 1  # nothing yet: step 0 stalls
    q.add_chunk(1, np.arange(8, dtype=np.float32).reshape(4, 2))
    assert [q.pop()[0] for _ in range(4)] == [0, 2, 4, 6]
    assert q.pop() is None and q.stalls == 2


def test_actions_for_executed_steps_are_dropped():
    q = ActionQueue(chunk_size=4)
    for _ in range(3):
        q.pop()
    assert q.add_chunk(1, chunk(1.0)) == 2  # steps 1, 2 already gone; 3, 4 kept
    assert q.dropped == 2
    assert q.add_chunk(0, chunk(1.0, n=2)) == 0 and q.stale_chunks == 1


def rows(n=4, dims=2):
    """A chunk whose row k reads k."""
    return np.repeat(np.arange(n, dtype=np.float32)[:, None], dims, axis=1)


def test_a_chunk_starts_after_the_actions_executed_since_its_observation():
    q = ActionQueue(chunk_size=4)
    q.pop(), q.pop()  # two steps stood still waiting for the first chunk: nothing executed
    assert q.add_answer(rows(), executed_since=0) == 4 and q.dropped == 0
    assert q.pop()[0] == 0  # row 0 from the pose the observation saw, not row 2
    # observed now; then one action executed and one step stalled (queue run dry on purpose)
    q = ActionQueue(chunk_size=4)
    q.add_chunk(0, rows(1))
    q.pop(), q.pop()
    assert q.add_answer(rows(), executed_since=1) == 3 and q.dropped == 1
    assert [q.pop()[0] for _ in range(3)] == [1, 2, 3]
    with pytest.raises(ValueError, match="executed_since"):
        q.add_answer(rows(), executed_since=-1)


@pytest.mark.parametrize("mode, expected", [
    ("latest_only", 1.0), ("average", 0.5), ("weighted_average", 0.7), ("conservative", 0.3),
])
def test_overlapping_chunks_are_aggregated(mode, expected):
    q = ActionQueue(chunk_size=4, aggregation=mode)
    q.add_chunk(0, chunk(0.0))
    q.add_chunk(2, chunk(1.0))
    assert [q.pop()[0] for _ in range(2)] == [0.0, 0.0]  # steps 0, 1: only the first chunk
    assert q.pop()[0] == pytest.approx(expected)  # step 2: both
    assert q.pop()[0] == pytest.approx(expected)
    assert q.pop()[0] == 1.0 and q.pop()[0] == 1.0  # steps 4, 5: only the second


def test_threshold_triggers_the_next_request():
    q = ActionQueue(chunk_size=4, chunk_size_threshold=0.5)
    assert q.needs_observation()
    q.add_chunk(0, chunk(0.0))
    assert not q.needs_observation()
    q.pop()
    assert not q.needs_observation()  # 3 left > 2
    q.pop()
    assert q.needs_observation()  # 2 left: half a chunk


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="aggregation"):
        ActionQueue(4, aggregation="median")
    with pytest.raises(ValueError, match="threshold"):
        ActionQueue(4, chunk_size_threshold=2.0)
    with pytest.raises(ValueError, match="2-D"):
        ActionQueue(4).add_chunk(0, np.zeros(3))


def test_reanchor_carries_the_pose_the_skipped_rows_would_have_moved():
    from sim_client.action_queue import reanchor

    actions = np.zeros((5, 7), np.float32)
    actions[:2, 0] = 0.5  # the plan's first two rows move +x by 1.0 in all
    actions[:, 6] = 1.0  # gripper
    executed = np.zeros((2, 7), np.float32)
    executed[:, 0] = 0.1  # the robot moved +x by 0.2 instead
    executed[:, 2] = -0.3  # and -z by 0.6 the plan did not ask for
    out = reanchor(actions, executed)
    assert out[:2].tolist() == actions[:2].tolist()  # rows already executed: untouched
    assert out[2:, 0].tolist() == pytest.approx([0.8, 0.0, 0.0])
    assert out[2:, 2].tolist() == pytest.approx([0.6, 0.0, 0.0])
    assert out[:, 6].tolist() == [1.0] * 5  # the gripper is not a pose increment
    actions[:2, 1] = 1.0  # 2.0 to make up, more than one row may take: the rest goes on
    assert reanchor(actions, executed)[2:, 1].tolist() == pytest.approx([1.0, 1.0, 0.0])
    assert reanchor(actions, executed[:0]).tolist() == actions.tolist()
    assert reanchor(actions, executed) is not actions


def test_the_queue_reanchors_for_the_actions_it_executed_not_its_stalls():
    old = np.zeros((4, 7), np.float32)
    old[:, 0] = 0.1
    new = np.zeros((4, 7), np.float32)
    new[:, 0] = 0.3
    for on, expected in [(True, [0.7, 0.3]), (False, [0.3, 0.3])]:
        q = ActionQueue(chunk_size=4, aggregation="latest_only", reanchor=on)
        q.pop()  # a stall: not an executed action
        q.add_answer(old, executed_since=0)
        q.pop(), q.pop()  # two of the old chunk's rows executed since the new observation
        q.add_answer(new, executed_since=2)
        # the new plan's rows 0, 1 (+0.6) were not executed, the old ones (+0.2) were
        assert [float(q.pop()[0]) for _ in range(2)] == pytest.approx(expected)


def test_stretch_moves_the_same_path_more_slowly():
    from sim_client.action_queue import stretch

    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (16, 7)).astype(np.float32)
    actions[:, 6] = np.where(np.arange(16) < 5, -1.0, 1.0)  # the gripper closes at row 5
    twice = stretch(actions, 2.0)
    assert twice.shape == (32, 7)
    assert (twice[0::2, :6] + twice[1::2, :6]) == pytest.approx(actions[:, :6], abs=1e-6)
    assert twice[0::2, 6].tolist() == twice[1::2, 6].tolist() == actions[:, 6].tolist()
    uneven = stretch(actions, 1.5)  # 24 rows; the path at every third row is the plan's
    assert uneven.shape == (24, 7)
    assert np.cumsum(uneven[:, :6], 0)[2::3] == pytest.approx(
        np.cumsum(actions[:, :6], 0)[1::2], abs=1e-5)
    assert np.abs(uneven[:, :6]).max() <= np.abs(actions[:, :6]).max()
    assert stretch(actions, 1.0).tolist() == actions.tolist()
    with pytest.raises(ValueError, match=">= 1"):
        stretch(actions, 0.5)


def test_observations_in_flight_are_spaced_by_executed_actions():
    from sim_client.action_queue import hold, may_send

    assert may_send(0, 0, 12, 1)  # none in flight
    assert not may_send(1, 50, 12, 1)  # one allowed
    assert not may_send(1, 3, 12, 3) and may_send(1, 4, 12, 3)  # 12 / 3 actions apart
    assert not may_send(3, 10, 12, 3)
    assert not may_send(1, 0, 0, 2) and may_send(1, 1, 0, 2)  # at least one action
    # stopped to look: past the limit, unless the newest in flight shows the still pose
    assert may_send(3, 1, 12, 3, looking=True) and not may_send(1, 0, 12, 3, looking=True)
    assert hold(1.0).tolist() == [0, 0, 0, 0, 0, 0, 1.0]


def test_enough_observations_in_flight_to_keep_the_queue_fed():
    from sim_client.action_queue import in_flight_for

    # a chunk of 16 answering a 4-step-old observation has 12 rows left: one at a time
    assert [in_flight_for(d, 16) for d in (0, 4, 8, 9, 12, 15, 20)] == [1, 1, 1, 2, 3, 3, 3]
    with pytest.raises(ValueError, match="positive"):
        in_flight_for(4, 0)


def gripping(grip_from: int, n=4):
    """A 7-D chunk moving +x, its gripper open (-1) before row ``grip_from``, closed after."""
    actions = np.zeros((n, 7), np.float32)
    actions[:, 0] = 0.1
    actions[:, 6] = np.where(np.arange(n) < grip_from, -1.0, 1.0)
    return actions


def test_a_gripper_change_planned_from_an_older_pose_waits_for_a_fresh_plan():
    for look in (False, True):
        q = ActionQueue(chunk_size=4, aggregation="latest_only", look_before_grip=look)
        q.add_answer(gripping(4), executed_since=0)  # fresh: planned from this pose
        q.pop(), q.pop()
        q.add_answer(gripping(3), executed_since=2)  # 2 actions late: rows 2 (open), 3 (close)
        assert q.pop()[6] == -1.0  # no change: executed
        if not look:
            assert q.pop()[6] == 1.0 and q.looks == 0
            continue
        assert q.pop() is None and q.looking and q.looks == 1 and len(q) == 0  # stopped
        assert q.needs_observation()
        assert q.add_answer(gripping(1), executed_since=1) == 0 and q.unlooked == 1  # older pose
        assert q.pop() is None and q.stalls == 2
        assert q.add_answer(gripping(1), executed_since=0) == 4 and not q.looking
        assert [float(q.pop()[6]) for _ in range(4)] == [-1.0, 1.0, 1.0, 1.0]  # fresh: closes
        assert q.looks == 1


def test_a_fresh_plan_may_change_the_gripper_at_once():
    q = ActionQueue(chunk_size=4, aggregation="latest_only", look_before_grip=True)
    q.add_answer(gripping(0), executed_since=0)  # the first chunk, waited for standing still
    assert q.pop()[6] == 1.0 and q.looks == 0
    q.reset()
    assert not q.looking and q.pop() is None and q.looks == 0
