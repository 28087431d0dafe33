"""A Zenoh router for one host of a topology (zenohd is not on the package index; eclipse-zenoh runs one).

    python -m services.router --listen tcp/10.213.0.1:7447 --connect tcp/10.213.0.2:7447,tcp/10.213.0.3:7447

The host's services are clients of it; it links to the other hosts' routers by the static endpoints given, with
multicast and gossip scouting off (services.zenoh_config). It publishes a 1 Hz Health like every service, so a
router that hangs or dies is reported by name, and counts there the sessions it refused (a certificate from
another CA, no password or a wrong one), logging the first of each cause.
"""

from __future__ import annotations

import logging
import os
import re
import threading
from collections import Counter
from dataclasses import dataclass

import zenoh

from .common import Node, ServiceConfig, run_main
from .zenoh_config import access_control

log = logging.getLogger("aion.router")


@dataclass
class RouterConfig(ServiceConfig):
    zenoh_mode: str = "router"
    """A router (the layout's hub for one host)."""
    connect: str = ""
    """The other hosts' routers, comma-separated (none: a one-host topology)."""
    listen: str = "tcp/127.0.0.1:7447"
    """Where this host's services and the other routers reach it."""
    acl_identities: str = ""
    """Comma-separated certificate names of the stack's services: with --tls-dir, access control admits these only,
    and Actions from the policy's alone (services.zenoh_config.access_control); '' turns access control off."""
    acl_routers: str = ""
    """Comma-separated certificate names of the other routers (they forward everything, Actions included)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.zenoh_mode != "router":
            raise ValueError(f"zenoh_mode={self.zenoh_mode!r}: services.router runs a router")
        if not self.listen:
            raise ValueError("listen='': a router must listen (e.g. tcp/10.213.0.1:7447)")
        if self.acl_identities and not self.tls_dir:
            raise ValueError("acl_identities without tls_dir: access control reads the certificates' names (give --tls-dir)")


ZENOH_LOG = "warn,zenoh_transport::unicast::establishment::accept=debug"
"""Zenoh's own log as the router keeps it: warnings, and the session handshakes it refuses (logged at debug)."""
REFUSALS = {"fatal alert": "tls", "Invalid password": "bad_password", "UsrPwd extension - Recv InitSyn. Expected extension": "no_password"}
"""Zenoh 1.10's log lines for a refused session (zenoh_link_tls, zenoh_transport's usrpwd.rs) -> the cause counted."""
ANSI = re.compile(r"\x1b\[[0-9;]*m")


class RefusalTap:
    """Zenoh logs from Rust to file descriptor 1, out of Python's reach: this puts a pipe there, passes every line
    on to the real stdout and counts each refused session in Health (``zenoh_refused/<cause>``), logging it once a
    cause in our own log. Must start before the session, as Zenoh's logger reads its target once."""

    def __init__(self, counters: Counter[str]) -> None:
        self.counters = counters
        read_fd, write_fd = os.pipe()
        self._stdout = os.dup(1)
        os.dup2(write_fd, 1)
        os.close(write_fd)
        threading.Thread(target=self._pump, args=(read_fd,), daemon=True, name="zenoh-log").start()
        zenoh.init_log_from_env_or(ZENOH_LOG)

    def _pump(self, read_fd: int) -> None:
        """Runs for the process's life: a pump that stopped would leave Zenoh blocked on a full pipe."""
        with os.fdopen(read_fd, "rb") as lines:
            for line in lines:
                try:
                    os.write(self._stdout, line)
                except OSError:
                    pass  # stdout gone: the line is lost, the count is not
                text = ANSI.sub("", line.decode(errors="replace"))
                for pattern, cause in REFUSALS.items():
                    if pattern in text:
                        self.counters[f"zenoh_refused/{cause}"] += 1
                        if self.counters[f"zenoh_refused/{cause}"] == 1:
                            log.warning("refused a session (%s): %s (further ones are counted in Health)", cause, text.strip()[-200:])


def main(cfg: RouterConfig) -> None:
    names = [n for n in cfg.acl_identities.split(",") if n]
    routers = [n for n in cfg.acl_routers.split(",") if n]
    acl = access_control(cfg.ns, names, [*routers, cfg.tls_identity or "router"]) if names else None
    refused: Counter[str] = Counter()
    RefusalTap(refused)
    with Node("router", cfg, acl) as node:
        node.counters = refused  # one tally: the tap's refusals beside the node's own counts
        log.info("router up: listening on %s, linked to %s%s", cfg.listen, cfg.connect or "no other router",
                 f"; mutual TLS, access for {', '.join(names)} (Actions: policy only)" if acl else "")
        for _ in node.loop(0.2):
            pass


if __name__ == "__main__":
    run_main(main, RouterConfig, "python -m services.router", __doc__ or "")
