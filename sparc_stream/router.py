"""`sparc router`: a Zenoh router for machines without the ``zenohd`` binary.

    sparc router --listen tcp/0.0.0.0:7447
    sparc router --zenoh-config deploy/zenoh/router.json5        # tuned queues, your own ACL
    sparc router --tls-dir /etc/sparc/pki/router                 # mutual TLS + the robots' ACL

It is a zenoh-python session in router mode: it routes between its clients and
peers (robots, edges, servers) and to other routers, as ``zenohd`` does, minus
zenohd's plugins (REST, storages). It runs until SIGINT/SIGTERM. With ``--tls-dir`` (a
router folder of ``sparc deploy certs``) it listens on TLS only, on tls/0.0.0.0:7447
unless told otherwise, admits only clients with a certificate of the deployment's CA and
lets each do what docs/DEPLOY.md's access control says.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import signal
import threading

from sparc_stream.config import ConfigError
from sparc_stream.deploy import DEFAULT_TLS_LISTEN
from sparc_stream.session import SessionError, config_from_args, open_session
from sparc_stream.session import add_arguments as add_zenoh_arguments

log = logging.getLogger(__name__)

DEFAULT_LISTEN = "tcp/0.0.0.0:7447"  # Zenoh's registered port


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_zenoh_arguments(parser)


def main(cfg, stop: threading.Event) -> int:
    if cfg.mode not in (None, "router"):
        raise ConfigError(f"sparc router runs in router mode, not --mode {cfg.mode}")
    cfg = dataclasses.replace(cfg, mode="router")
    if not cfg.listen and cfg.zenoh_config is None:
        listen = DEFAULT_TLS_LISTEN if cfg.tls_dir is not None else DEFAULT_LISTEN
        cfg = dataclasses.replace(cfg, listen=(listen,))
    with open_session(cfg) as zs:
        log.info("zenoh router %s up, listening on %s", zs.info.zid(),
                 list(cfg.listen) or f"the endpoints of {cfg.zenoh_config}")
        while not stop.wait(0.5):
            pass
    log.info("router stopped")
    return 0


def run(args) -> int:
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT,
                                                                      signal.SIGTERM)}
    try:
        return main(config_from_args(args), stop)
    except (ConfigError, SessionError) as e:
        log.error("router: %s", e)
        return 2
    finally:
        for s, old in previous.items():
            signal.signal(s, old)
