"""How services reach each other: every Zenoh configuration the stack builds, in one place.

Two layouts (docs/architecture.md):

* one host (the default): every process a **peer** on loopback; the sim listens on the rendezvous endpoint and
  the others connect there, then reach each other directly (gossip); multicast scouting off.
* several hosts (``--topology``, services.topology): a **router** per host (services.router), the routers
  connected to each other by static endpoints; each service a **client** of its own host's router; multicast and
  gossip scouting off, so nothing is discovered that the topology does not name; shared memory off, so every
  payload crosses the hosts' links (namespaces of one machine share /dev/shm). Every link is TLS with mutual
  authentication (services.certs makes the CA and one certificate per identity: its common name is the service's
  role, or ``router-<n>``) and a per-identity password on top, and the routers' access control admits only the
  stack's identities, and Actions only from the policy's.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
"""The sim service listens here by default and the other services connect to it; peers then find each other
through it (gossip) with multicast scouting off. Loopback only."""
MODES = ("peer", "client", "router")


ACL_MESSAGES = ("put", "delete", "declare_subscriber", "query", "reply", "declare_queryable", "liveliness_token",
                "declare_liveliness_subscriber", "liveliness_query")
"""Every message kind Zenoh's access control filters."""
ACTION_PUBLISHERS = ("policy",)
"""The only identities whose Actions a router lets in."""


def tls_settings(tls_dir: str, identity: str) -> dict[str, Any]:
    """Mutual TLS from a services.certs folder: trust its CA only, present ``identity``'s certificate both ways."""
    d = Path(tls_dir)
    missing = [p for p in (d / "ca.pem", d / f"{identity}.pem", d / f"{identity}.key") if not p.is_file()]
    if missing:
        raise ValueError(f"tls_dir={tls_dir!r}: no {missing[0].name} for identity {identity!r} (python -m services.certs makes them)")
    cert, key = str(d / f"{identity}.pem"), str(d / f"{identity}.key")
    return {"root_ca_certificate": str(d / "ca.pem"), "enable_mtls": True, "verify_name_on_connect": True,
            "listen_certificate": cert, "listen_private_key": key, "connect_certificate": cert, "connect_private_key": key}


def auth_settings(tls_dir: str, identity: str, router: bool) -> dict[str, Any]:
    """Zenoh's user/password authentication on top of the certificates: each identity logs in with its own password
    from the services.certs folder; a router also checks everyone's against the folder's ``users.txt``."""
    d = Path(tls_dir)
    if not (d / f"{identity}.password").is_file():
        raise ValueError(f"tls_dir={tls_dir!r}: no {identity}.password (python -m services.certs makes it)")
    out: dict[str, Any] = {"user": identity, "password": (d / f"{identity}.password").read_text().strip()}
    if router:
        out["dictionary_file"] = str(d / "users.txt")
    return out


def access_control(ns: str, identities: list[str], routers: list[str]) -> dict[str, Any]:
    """A router's access control: nothing for a certificate it does not know (deny by default); everything in the
    namespace for the stack's identities; no Action put from any but ACTION_PUBLISHERS (routers forward them, so they
    are never denied)."""
    not_publishers = [i for i in identities if i not in ACTION_PUBLISHERS]
    return {"enabled": True, "default_permission": "deny",
            "rules": [{"id": "stack", "permission": "allow", "flows": ["ingress", "egress"], "messages": list(ACL_MESSAGES),
                       "key_exprs": [f"{ns}/**"]},
                      {"id": "actions", "permission": "deny", "flows": ["ingress"], "messages": ["put", "delete"],
                       "key_exprs": [f"{ns}/policy/action"]}],
            "subjects": [{"id": "stack", "cert_common_names": [*identities, *routers]},
                         {"id": "not-action-publishers", "cert_common_names": not_publishers}],
            "policies": [{"rules": ["stack"], "subjects": ["stack"]}, {"rules": ["actions"], "subjects": ["not-action-publishers"]}]}


def session_config(mode: str = "peer", connect: str = "", listen: str = "", file: str = "", tls: dict[str, Any] | None = None,
                   acl: dict[str, Any] | None = None, auth: dict[str, Any] | None = None) -> zenoh.Config:
    """A session's configuration: ``file`` (a Zenoh JSON5 file) if given, else the layout's defaults for ``mode``;
    ``connect`` and ``listen`` (comma-separated endpoints) on top, then ``tls`` (tls_settings) and a router's ``acl``
    (access_control). A peer with no listen endpoint listens on an ephemeral loopback port; a client never listens."""
    if mode not in MODES:
        raise ValueError(f"zenoh mode {mode!r} unknown; valid: {list(MODES)}")
    conf = zenoh.Config.from_file(file) if file else zenoh.Config()
    if not file:
        conf.insert_json5("mode", json.dumps(mode))
        conf.insert_json5("scouting/multicast/enabled", "false")
        if mode != "peer":
            conf.insert_json5("scouting/gossip/enabled", "false")  # routes come from the topology's endpoints only
            # The topology's hosts are namespaces of one machine and share its /dev/shm, so Zenoh would hand large
            # payloads from host to host through it; between real hosts they cross the network, so here they must too.
            conf.insert_json5("transport/shared_memory/enabled", "false")
    connects = [e for e in connect.split(",") if e]
    listens = [e for e in listen.split(",") if e]
    if connects:
        conf.insert_json5("connect/endpoints", json.dumps(connects))
    if listens:
        if mode == "client":
            raise ValueError(f"listen={listen!r}: a Zenoh client does not listen; connect it to its host's router")
        conf.insert_json5("listen/endpoints", json.dumps(listens))
    elif not file and mode == "peer":
        conf.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
    if tls is not None:
        conf.insert_json5("transport/link/tls", json.dumps(tls))
    if acl is not None:
        conf.insert_json5("access_control", json.dumps(acl))
    if auth is not None:
        conf.insert_json5("transport/auth/usrpwd", json.dumps(auth))
    return conf
