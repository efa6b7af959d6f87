"""Helpers every loopback test shares (importable by name: ``tests/`` holds the rootdir
conftest, so pytest puts it on ``sys.path``).

``local`` is a peer Zenoh config with multicast and gossip scouting off and no scouting
delay: sessions meet only through the explicit ``listen``/``connect`` endpoints given.
``wait_for`` polls a condition until it holds or ``timeout`` seconds pass.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from sparc_stream.session import ZenohConfig


def local(**kw) -> ZenohConfig:
    return ZenohConfig(mode="peer", multicast_scouting=False, gossip_scouting=False,
                       scouting_delay_ms=0, **kw)


def wait_for(cond: Callable[[], bool], timeout: float = 10.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.01)
    return bool(cond())
