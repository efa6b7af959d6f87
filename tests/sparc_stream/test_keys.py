from __future__ import annotations

import pytest
import zenoh

from sparc_stream import keys


def test_key_expressions_follow_the_design_table():
    assert keys.raw("r1", "agentview") == "sparc/r1/raw/agentview"
    assert keys.obs("r1") == "sparc/r1/obs"
    assert keys.frame("r1", "agentview") == "sparc/r1/frame/agentview"
    assert keys.actions("r1") == "sparc/r1/actions"
    assert keys.control("r1") == "sparc/r1/control"
    assert keys.telemetry("r1") == "sparc/r1/telemetry"
    assert keys.liveliness("r1", "server") == "sparc/r1/alive/server"


@pytest.mark.parametrize("name", ["", "a/b", "cam*", "x$", "q?", "h#", "a b", "tab\t", "nl\n",
                                  "x" * (keys.MAX_NAME + 1), 3, None])
def test_bad_names_are_refused(name):
    with pytest.raises(keys.InvalidName):
        keys.check_name(name)
    with pytest.raises(keys.InvalidName):
        keys.frame("robot0", name)
    with pytest.raises(keys.InvalidName):
        keys.obs(name)


def test_wildcards_match_the_concrete_keys_they_should():
    frames = zenoh.KeyExpr(keys.all_frames("r1"))
    assert frames.intersects(zenoh.KeyExpr(keys.frame("r1", "agentview")))
    assert not frames.intersects(zenoh.KeyExpr(keys.frame("r2", "agentview")))
    assert not frames.intersects(zenoh.KeyExpr(keys.raw("r1", "agentview")))
    assert zenoh.KeyExpr(keys.all_raw("r1")).intersects(zenoh.KeyExpr(keys.raw("r1", "c")))
    everything = zenoh.KeyExpr(keys.robot_all("r1"))
    for k in (keys.obs("r1"), keys.actions("r1"), keys.frame("r1", "c"), keys.control("r1")):
        assert everything.intersects(zenoh.KeyExpr(k))
    assert not everything.intersects(zenoh.KeyExpr(keys.obs("r2")))
    tele = zenoh.KeyExpr(keys.all_telemetry())
    assert tele.intersects(zenoh.KeyExpr(keys.telemetry("r2")))
    alive = zenoh.KeyExpr(keys.all_liveliness())
    assert alive.intersects(zenoh.KeyExpr(keys.liveliness("r9", "edge")))
    assert zenoh.KeyExpr(keys.all_frames("*")).intersects(zenoh.KeyExpr(keys.frame("r7", "c")))


def test_wildcard_helpers_validate_the_robot():
    with pytest.raises(keys.InvalidName):
        keys.all_frames("r/**")


@pytest.mark.parametrize("key,expected", [
    ("sparc/r1/frame/agentview", ("r1", "frame", "agentview")),
    ("sparc/r1/raw/c", ("r1", "raw", "c")),
    ("sparc/r1/obs", ("r1", "obs", "")),
    ("sparc/r1/alive/server", ("r1", "alive", "server")),
])
def test_parse(key, expected):
    assert keys.parse(key) == expected


@pytest.mark.parametrize("key", ["sparc/r1", "other/r1/obs", "sparc/r1/bogus", "sparc/r1/frame",
                                 "sparc/r1/obs/extra", "sparc/r1/frame/a/b", "sparc/*/obs"])
def test_parse_refuses_other_keys(key):
    with pytest.raises((keys.InvalidKey, keys.InvalidName)):
        keys.parse(key)
