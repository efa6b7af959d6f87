"""A kernel-shaped link for `sparc bench link --shaper tbf`: a network namespace for the
server, joined to this one by a veth pair whose robot-side end limits the uplink with
``tc qdisc ... tbf``.

    with TbfLink(up_kbit=1000, queue_bytes=250_000) as link:
        argv = link.wrap(["sparc", "server", ...])      # runs inside the namespace
        link.host_ip, link.ns_ip                         # the two ends' addresses
        link.stats()                                     # tc's sent/dropped/overlimits

Needs root and ``ip``/``tc`` (iproute2); :func:`available` says whether this machine
lets us. Only the rate lives in the kernel: the ``netem`` qdisc (delay, loss) is often
missing (no kernel module), so delay and loss stay with the user-space relay.
"""

from __future__ import annotations

import logging
import os
import re
import shutil
import subprocess

from sparc_stream.config import ConfigError

log = logging.getLogger(__name__)

MTU = 1500


class NetnsError(ConfigError):
    """The namespace, the veth pair or the qdisc could not be set up."""


def _run(*argv: str) -> str:
    try:
        out = subprocess.run(argv, capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired) as e:
        raise NetnsError(f"{' '.join(argv)}: {e}") from e
    if out.returncode != 0:
        raise NetnsError(f"{' '.join(argv)} failed ({out.returncode}): "
                         f"{(out.stderr or out.stdout).strip()}")
    return out.stdout


def available() -> str | None:
    """None if namespaces, veth and tbf work here; else why not."""
    if os.geteuid() != 0:
        return "needs root (network namespaces and tc)"
    for tool in ("ip", "tc"):
        if shutil.which(tool) is None:
            return f"no {tool!r} on PATH (iproute2)"
    try:
        with TbfLink(up_kbit=1000, queue_bytes=100_000):
            pass
    except NetnsError as e:
        return str(e)
    return None


def burst_bytes(kbit: float) -> int:
    """tbf's bucket: 10 ms of the rate, at least two full packets (smaller ones cannot
    reach the rate at the kernel's timer resolution)."""
    return max(2 * (MTU + 100), int(kbit * 1e3 / 8 * 0.01))


class TbfLink:
    """``up_kbit`` (robot -> server) and, if non-zero, ``down_kbit`` shaped by tbf with a
    ``queue_bytes`` limit; the namespace and both veth ends go away on exit."""

    def __init__(self, up_kbit: float, queue_bytes: int, down_kbit: float = 0.0) -> None:
        if not up_kbit > 0 or down_kbit < 0 or queue_bytes <= 0:
            raise ConfigError(f"tbf needs up_kbit > 0 (got {up_kbit}), down_kbit >= 0 "
                              f"(got {down_kbit}) and queue_bytes > 0 (got {queue_bytes})")
        self.up_kbit, self.down_kbit, self.queue_bytes = up_kbit, down_kbit, queue_bytes
        n = os.getpid() % 50000
        self.ns = f"sparc-link-{n}"
        self.host_dev, self.ns_dev = f"spl{n}h", f"spl{n}n"  # at most 15 characters
        octet = n % 250 + 1
        self.host_ip, self.ns_ip = f"10.231.{octet}.1", f"10.231.{octet}.2"
        self._up = False

    def __enter__(self) -> TbfLink:
        _run("ip", "netns", "add", self.ns)
        self._up = True
        try:
            _run("ip", "link", "add", self.host_dev, "type", "veth", "peer", "name",
                 self.ns_dev)
            _run("ip", "link", "set", self.ns_dev, "netns", self.ns)
            _run("ip", "addr", "add", f"{self.host_ip}/30", "dev", self.host_dev)
            _run("ip", "link", "set", self.host_dev, "up")
            self._in_ns("ip", "addr", "add", f"{self.ns_ip}/30", "dev", self.ns_dev)
            self._in_ns("ip", "link", "set", self.ns_dev, "up")
            self._in_ns("ip", "link", "set", "lo", "up")
            _run(*self._tbf(self.host_dev, self.up_kbit))
            if self.down_kbit:
                self._in_ns(*self._tbf(self.ns_dev, self.down_kbit))
        except BaseException:
            self.__exit__(None, None, None)
            raise
        log.info("tbf link: %s (%s) -> namespace %s (%s), up %g kbit/s, down %s, limit %d B",
                 self.host_dev, self.host_ip, self.ns, self.ns_ip, self.up_kbit,
                 f"{self.down_kbit:g} kbit/s" if self.down_kbit else "unlimited",
                 self.queue_bytes)
        return self

    def __exit__(self, *exc) -> None:
        if not self._up:
            return
        self._up = False
        # Deleting the namespace deletes its veth end, and with it (soon) the peer end.
        _run("ip", "netns", "del", self.ns)
        try:
            _run("ip", "link", "del", self.host_dev)
        except NetnsError as e:
            if "Cannot find device" not in str(e):
                raise

    def _tbf(self, dev: str, kbit: float) -> list[str]:
        return ["tc", "qdisc", "add", "dev", dev, "root", "tbf", "rate", f"{kbit:g}kbit",
                "burst", str(burst_bytes(kbit)), "limit", str(self.queue_bytes)]

    def _in_ns(self, *argv: str) -> str:
        return _run("ip", "netns", "exec", self.ns, *argv)

    def wrap(self, argv: list[str]) -> list[str]:
        """``argv`` run inside the namespace (``ip netns exec`` execs it: same pid)."""
        return ["ip", "netns", "exec", self.ns, *argv]

    def stats(self) -> dict[str, dict[str, int]]:
        """What tbf did: ``up`` (and ``down``) sent_bytes, sent_packets, dropped, overlimits."""
        out = {"up": _qdisc_stats(_run("tc", "-s", "qdisc", "show", "dev", self.host_dev))}
        if self.down_kbit:
            out["down"] = _qdisc_stats(self._in_ns("tc", "-s", "qdisc", "show", "dev",
                                                   self.ns_dev))
        return out


_SENT = re.compile(r"Sent (\d+) bytes (\d+) pkt \(dropped (\d+), overlimits (\d+)")


def _qdisc_stats(text: str) -> dict[str, int]:
    m = _SENT.search(text)
    if m is None:
        raise NetnsError(f"cannot read tc's statistics from: {text.strip()!r}")
    sent, packets, dropped, overlimits = map(int, m.groups())
    return {"sent_bytes": sent, "sent_packets": packets, "dropped": dropped,
            "overlimits": overlimits}
