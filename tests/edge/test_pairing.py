"""Raw frames meet their observation by seq, whichever arrives first, or are dropped."""

from __future__ import annotations

import numpy as np

from edge.pairing import MAX_PENDING, Pairer
from sparc_stream import wire

CAMS = ("agentview", "robot0_eye_in_hand")


def obs(seq: int, cameras=CAMS) -> wire.Obs:
    return wire.Obs(seq=seq, capture_ns=1, robot="r", task="t", instruction="i",
                    state=np.full(9, seq, np.float32), cameras=cameras, height=4, width=4)


def raw(seq: int, cam: str) -> wire.RawFrame:
    return wire.RawFrame(robot="r", camera=cam, seq=seq, capture_ns=100 + seq,
                         image=np.full((4, 4, 3), seq, np.uint8))


def test_frames_before_their_obs_are_paired_when_it_arrives():
    p = Pairer(max_pending_s=1.0)
    assert p.add_raw(raw(5, CAMS[0]), now=0.0, now_ns=10) is None
    assert p.add_raw(raw(5, CAMS[1]), now=0.1, now_ns=20) is None
    jobs = p.add_obs(obs(5), now=0.2)
    assert [(j.camera, j.obs.seq, j.capture_ns, j.received_ns) for j in jobs] == [
        (CAMS[0], 5, 105, 10), (CAMS[1], 5, 105, 20)]
    assert jobs[0].image[0, 0, 0] == 5 and jobs[0].received == 0.0
    assert p.pending() == (0, 0)


def test_an_obs_before_its_frames_waits_for_each_camera():
    p = Pairer(max_pending_s=1.0)
    assert p.add_obs(obs(7), now=0.0) == []
    job = p.add_raw(raw(7, CAMS[1]), now=0.1, now_ns=1)
    assert job is not None and job.camera == CAMS[1] and job.obs.state[0] == 7
    assert p.pending() == (1, 0)
    assert p.add_raw(raw(7, CAMS[0]), now=0.2, now_ns=2).camera == CAMS[0]
    assert p.pending() == (0, 0)


def test_frames_of_another_seq_do_not_pair():
    p = Pairer(max_pending_s=1.0)
    p.add_obs(obs(7), now=0.0)
    assert p.add_raw(raw(8, CAMS[0]), now=0.0, now_ns=0) is None
    assert p.pending() == (1, 1)


def test_halves_without_a_partner_expire_and_are_counted():
    p = Pairer(max_pending_s=0.5)
    p.add_obs(obs(1), now=0.0)  # two cameras waiting
    p.add_raw(raw(2, CAMS[0]), now=0.3, now_ns=0)
    p.expire(now=0.6)
    assert p.pending() == (0, 1) and p.dropped["obs_unpaired"] == 2
    p.expire(now=0.9)
    assert p.pending() == (0, 0) and p.dropped["raw_unpaired"] == 1
    assert p.add_obs(obs(2), now=1.0) == []  # its frame is gone


def test_the_tables_stay_bounded():
    p = Pairer(max_pending_s=100.0)
    for seq in range(MAX_PENDING + 5):
        p.add_raw(raw(seq, CAMS[0]), now=0.0, now_ns=0)
        p.add_obs(obs(seq + 10_000), now=0.0)
    assert p.pending() == (MAX_PENDING, MAX_PENDING)
    assert p.dropped["raw_overflow"] == 5 and p.dropped["obs_overflow"] == 5
    assert p.add_obs(obs(0), now=0.0) == []  # the oldest frame was the one dropped
    assert len(p.add_obs(obs(MAX_PENDING + 4), now=0.0)) == 1


def test_a_repeated_seq_replaces_the_earlier_half():
    p = Pairer(max_pending_s=1.0)
    p.add_raw(raw(3, CAMS[0]), now=0.0, now_ns=0)
    p.add_raw(raw(3, CAMS[0]), now=0.1, now_ns=5)
    assert p.dropped["raw_replaced"] == 1
    (job,) = p.add_obs(obs(3, cameras=(CAMS[0],)), now=0.2)
    assert job.received_ns == 5
