"""A Zenoh router for one host of a topology (zenohd is not on the package index; eclipse-zenoh runs one).

    python -m services.router --listen tcp/10.213.0.1:7447 --connect tcp/10.213.0.2:7447,tcp/10.213.0.3:7447

The host's services are clients of it; it links to the other hosts' routers by the static endpoints given, with
multicast and gossip scouting off (services.zenoh_config). It publishes a 1 Hz Health like every service, so a
router that hangs or dies is reported by name.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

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


def main(cfg: RouterConfig) -> None:
    names = [n for n in cfg.acl_identities.split(",") if n]
    routers = [n for n in cfg.acl_routers.split(",") if n]
    acl = access_control(cfg.ns, names, [*routers, cfg.tls_identity or "router"]) if names else None
    with Node("router", cfg, acl) as node:
        log.info("router up: listening on %s, linked to %s%s", cfg.listen, cfg.connect or "no other router",
                 f"; mutual TLS, access for {', '.join(names)} (Actions: policy only)" if acl else "")
        for _ in node.loop(0.2):
            pass


if __name__ == "__main__":
    run_main(main, RouterConfig, "python -m services.router", __doc__ or "")
