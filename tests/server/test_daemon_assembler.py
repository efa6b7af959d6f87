"""Frames and observations assembled by obs seq in stream order; the drop-oldest slot."""

from __future__ import annotations

import threading

import numpy as np

from server.assembler import LOST_OBS_AFTER_S, MAX_QUEUED, Arrival, Assembler
from server.serving import LatestSlot
from sparc_stream import wire

CAMS = ("agentview", "robot0_eye_in_hand")


def obs(seq: int, cameras=CAMS) -> wire.Obs:
    return wire.Obs(seq=seq, capture_ns=1, robot="r", task="t", instruction="i",
                    state=np.full(9, seq, np.float32), cameras=cameras, height=8, width=8)


def arrival(cam: str, seq: int, obs_seq: int, at: float = 0.0) -> Arrival:
    frame = wire.Frame(codec="raw", model="", weights_hash="", height=8, width=8, seq=seq,
                       refresh=True, depends_on=(), state_checksum=0, payload=b"x",
                       latent_bytes=1, robot="r", camera=cam, obs_seq=obs_seq)
    return Arrival(frame, received_ns=0, received=at, wire_bytes=100)


def drain(a: Assembler) -> list[tuple[str, int, int]]:
    out = []
    while (got := a.next_decodable()) is not None:
        cam, arr, o = got
        out.append((cam, arr.frame.seq, o.seq))
    return out


def image(v: int) -> np.ndarray:
    return np.full((8, 8, 3), v, np.uint8)


def test_frames_wait_for_their_obs_and_keep_stream_order():
    a = Assembler(CAMS, max_age_s=1.0)
    a.add_frame(CAMS[0], arrival(CAMS[0], seq=0, obs_seq=10))
    a.add_frame(CAMS[0], arrival(CAMS[0], seq=1, obs_seq=11))
    a.add_obs(obs(11), now=0.0)
    assert drain(a) == []  # frame 1 waits behind frame 0, whose obs is unknown
    a.add_obs(obs(10), now=0.0)
    assert drain(a) == [(CAMS[0], 0, 10), (CAMS[0], 1, 11)]


def test_an_obs_completes_when_every_camera_is_decoded():
    a = Assembler(CAMS, max_age_s=1.0)
    a.add_obs(obs(5), now=0.0)
    a.add_frame(CAMS[1], arrival(CAMS[1], 0, 5, at=0.1))
    a.add_frame(CAMS[0], arrival(CAMS[0], 0, 5, at=0.2))
    drain(a)
    assert a.decoded(CAMS[0], 5, image(1), {"decode_ms.agentview": 2.0}, now=0.3) is None
    done = a.decoded(CAMS[1], 5, image(2), {"decode_ms.robot0_eye_in_hand": 3.0}, now=0.4)
    assert done is not None and done.obs.seq == 5
    assert done.images[CAMS[1]][0, 0, 0] == 2 and set(done.timings) == {
        "decode_ms.agentview", "decode_ms.robot0_eye_in_hand"}
    assert (done.first_frame, done.completed) == (0.1, 0.4)
    assert a.decoded(CAMS[0], 5, image(1), {}, now=0.5) is None  # already served
    assert a.dropped["frame_late"] == 1


def test_a_newer_complete_obs_drops_the_incomplete_older_ones():
    a = Assembler(CAMS, max_age_s=1.0)
    a.add_obs(obs(1), now=0.0)
    a.add_obs(obs(2), now=0.0)
    a.decoded(CAMS[0], 1, image(1), {}, now=0.0)  # obs 1 lost its other camera's frame
    a.decoded(CAMS[0], 2, image(2), {}, now=0.0)
    assert a.decoded(CAMS[1], 2, image(2), {}, now=0.0).obs.seq == 2
    assert a.dropped["obs_incomplete"] == 1
    assert a.decoded(CAMS[1], 1, image(1), {}, now=0.0) is None


def test_a_failed_frame_kills_its_obs_but_later_frames_still_decode():
    a = Assembler(CAMS, max_age_s=1.0)
    a.add_obs(obs(1), now=0.0)
    a.failed(1)
    assert a.dropped["obs_decode_failed"] == 1
    a.add_frame(CAMS[0], arrival(CAMS[0], 0, 1))
    assert drain(a) == [(CAMS[0], 0, 1)]  # its state is still there for the stream's memory
    assert a.decoded(CAMS[0], 1, image(0), {}, now=0.0) is None


def test_old_observations_and_orphan_frames_expire():
    a = Assembler(CAMS, max_age_s=1.0)
    a.add_obs(obs(1), now=0.0)
    a.add_frame(CAMS[0], arrival(CAMS[0], 0, obs_seq=99, at=0.0))  # its obs never comes
    a.expire(now=0.5)
    assert a.queued() == 1 and not a.dropped
    a.expire(now=1.5)
    assert a.dropped["obs_timeout"] == 1 and a.dropped["frame_without_obs.agentview"] == 1
    assert a.queued() == 0
    a.add_frame(CAMS[0], arrival(CAMS[0], 1, obs_seq=1, at=1.5))
    assert drain(a) == [(CAMS[0], 1, 1)]  # a late frame still finds the state it needs
    a.expire(now=2.6)
    a.add_frame(CAMS[0], arrival(CAMS[0], 2, obs_seq=1, at=2.6))
    assert drain(a) == []  # after twice the age the record is gone


def test_queues_stay_bounded():
    a = Assembler(CAMS, max_age_s=100.0)
    for i in range(MAX_QUEUED + 3):
        a.add_frame(CAMS[0], arrival(CAMS[0], i, obs_seq=1000 + i))
    assert a.queued() == MAX_QUEUED and a.dropped["frame_overflow.agentview"] == 3


def test_a_repeated_obs_seq_starts_a_new_record():
    a = Assembler(CAMS, max_age_s=1.0)
    a.add_obs(obs(3), now=0.0)
    a.decoded(CAMS[0], 3, image(1), {}, now=0.0)
    a.add_obs(obs(3), now=0.1)
    assert a.dropped["obs_replaced"] == 1
    assert a.decoded(CAMS[1], 3, image(2), {}, now=0.2) is None  # the old image is gone


def test_the_slot_keeps_only_the_newest():
    slot = LatestSlot()
    assert slot.get(timeout=0.01) is None
    assert slot.put(1) is None
    assert slot.put(2) == 1  # the older one is dropped, and said so
    assert slot.get(timeout=0.01) == 2
    assert slot.get(timeout=0.01) is None


def test_the_slot_wakes_a_waiting_reader():
    slot, got = LatestSlot(), []
    reader = threading.Thread(target=lambda: got.append(slot.get(timeout=5.0)))
    reader.start()
    slot.put("obs")
    reader.join(5.0)
    assert got == ["obs"]


def test_a_frame_whose_obs_was_lost_stops_blocking_its_camera():
    a = Assembler(CAMS, max_age_s=10.0)
    a.add_frame(CAMS[0], arrival(CAMS[0], 0, obs_seq=10, at=0.0))  # obs 10 is lost
    a.add_obs(obs(11), now=0.05)
    a.add_frame(CAMS[0], arrival(CAMS[0], 1, obs_seq=11, at=0.06))
    assert a.blocked() and drain(a) == []
    assert a.next_decodable(now=0.06 + LOST_OBS_AFTER_S / 2) is None  # it may be reordered
    got = a.next_decodable(now=0.06 + LOST_OBS_AFTER_S)
    assert (got[0], got[1].frame.seq, got[2].seq) == (CAMS[0], 1, 11)
    assert a.dropped["frame_obs_lost.agentview"] == 1 and not a.blocked()


def test_a_reordered_older_obs_does_not_drop_a_newer_one():
    a = Assembler(CAMS, max_age_s=1.0)
    a.add_obs(obs(2), now=0.0)
    a.add_obs(obs(1), now=0.0)  # overtaken on the way
    for seq in (1, 2):
        a.decoded(CAMS[0], seq, image(seq), {}, now=0.0)
    assert a.decoded(CAMS[1], 1, image(1), {}, now=0.0).obs.seq == 1
    assert a.decoded(CAMS[1], 2, image(2), {}, now=0.0).obs.seq == 2
    assert a.dropped["obs_incomplete"] == 0


def test_every_observation_given_up_is_listed_with_its_reason():
    a = Assembler(CAMS, max_age_s=1.0)
    for seq in (1, 2, 3, 4):
        a.add_obs(obs(seq), now=0.0)
    a.failed(1)
    a.failed(1)  # a second camera's failure: still one entry
    a.failed(2, "stale_camera")
    for cam in CAMS:
        a.decoded(cam, 4, image(4), {}, now=0.1)  # completes: 3 can never complete
    a.add_frame(CAMS[0], arrival(CAMS[0], 0, obs_seq=9, at=0.0))  # obs 9 never comes
    a.add_obs(obs(5), now=0.2)
    a.expire(now=1.5)
    assert a.gave_up == [(1, "decode_failed"), (2, "stale_camera"), (3, "incomplete"),
                         (5, "timeout"), (9, "obs_lost")]
    assert all(reason in wire.DROP_REASONS for _, reason in a.gave_up)


def test_frames_overdue_follow_the_servers_own_pace():
    a = Assembler(CAMS, max_age_s=2.0, frames_overdue_s=0.25)
    a.add_obs(obs(1), now=0.0)
    a.expire(now=1.0)
    assert a.overdue_s() == 2.0 and not a.gave_up  # nothing completed yet: no pace known
    for cam in CAMS:
        a.decoded(cam, 1, image(1), {}, now=1.05)  # 1.05 s after its obs: the first is slow
    assert a.overdue_s() == 2.0  # capped at max_age_s
    a = Assembler(CAMS, max_age_s=2.0, frames_overdue_s=0.25)
    a.add_obs(obs(1), now=0.0)
    for cam in CAMS:
        a.decoded(cam, 1, image(1), {}, now=0.02)
    assert a.overdue_s() == 0.25  # the floor, over 3 x 20 ms
    a.add_obs(obs(2), now=1.0)
    a.decoded(CAMS[0], 2, image(2), {}, now=1.01)  # the other camera's frame was lost
    a.expire(now=1.2)
    assert not a.gave_up
    a.expire(now=1.26)
    assert a.gave_up == [(2, "frames_overdue")] and a.dropped["obs_frames_overdue"] == 1
    a.add_obs(obs(3), now=2.0)
    for cam in CAMS:
        a.decoded(cam, 3, image(3), {}, now=2.2)  # a slower edge: 200 ms per observation
    assert abs(a.overdue_s() - 0.6) < 1e-9  # three times the slowest recent completion


def test_one_observations_frames_come_out_together_and_later_ones_wait_their_turn():
    a = Assembler(CAMS, max_age_s=1.0)
    a.add_obs(obs(1), now=0.0)
    a.add_obs(obs(2), now=0.0)
    a.add_frame(CAMS[0], arrival(CAMS[0], 0, 1))
    a.add_frame(CAMS[0], arrival(CAMS[0], 1, 2))  # camera 0 is one observation ahead
    a.add_frame(CAMS[1], arrival(CAMS[1], 0, 1))
    got = [(cam, arr.frame.obs_seq) for cam, arr, _ in a.next_observation()]
    assert got == [(CAMS[0], 1), (CAMS[1], 1)]
    assert [(cam, arr.frame.obs_seq) for cam, arr, _ in a.next_observation()] == [(CAMS[0], 2)]
    assert a.next_observation() == []
