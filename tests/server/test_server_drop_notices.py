"""The server tells the robot, on its actions key, each observation it gives up on.

One ``ObsDropped`` per observation, with the reason, and nothing for one it answers;
a frame lost on the way is given up once it is overdue, long before ``max_obs_age_s``.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
from server_rig import CAMS, ROBOT, image, wait_for

from codec.registry import make_encoder
from sparc_stream import wire


def test_each_observation_given_up_gets_one_notice_with_its_reason(rig_factory):
    rig = rig_factory("jpeg", max_obs_age_s=2.0, frames_overdue_s=0.25)
    good = make_encoder("jpeg").encode(image(0))
    rig.obs(0)
    for c in CAMS:
        rig.frame(c, good, 0)
    assert wait_for(lambda: rig.answered() == [0])  # the server's pace is known now

    t0 = time.perf_counter()
    rig.obs(1)
    rig.frame(CAMS[0], good, 1)  # the other camera's frame is lost on the way
    assert wait_for(lambda: 1 in rig.told_dropped(), timeout=2.0)
    told_after = time.perf_counter() - t0
    assert rig.told_dropped()[1] == "frames_overdue"
    assert told_after < 1.0, told_after  # not max_obs_age_s (2 s), nor the robot's timeout

    rig.obs(2)
    rig.frame(CAMS[0], dataclasses.replace(good, payload=b"\xff\xd8 not a jpeg"), 2)
    rig.frame(CAMS[1], good, 2)
    rig.obs_pub.put(wire.Obs(seq=3, capture_ns=time.time_ns(), robot=ROBOT, task="lift",
                             instruction="pick up the red cube", state=np.zeros(5, np.float32),
                             cameras=CAMS, height=32, width=32))  # the wrong state size
    assert wait_for(lambda: {2, 3} <= set(rig.told_dropped()))
    rig.obs(4)
    for c in CAMS:
        rig.frame(c, good, 4)
    assert wait_for(lambda: rig.answered() == [0, 4])
    time.sleep(0.5)  # room for a second notice, or one for an answered observation
    assert rig.told_dropped() == {1: "frames_overdue", 2: "decode_failed", 3: "refused"}
    assert len(rig.dropped.all()) == 3
    assert all(d.server_id == "s1" and d.robot == ROBOT for d in rig.dropped.all())
    for reason in ("frames_overdue", "decode_failed", "refused"):
        assert rig.metrics.counter(f"told_dropped.{reason}") == 1
