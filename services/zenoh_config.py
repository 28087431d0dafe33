"""How services reach each other: every Zenoh configuration the stack builds, in one place.

Two layouts (docs/architecture.md):

* one host (the default): every process a **peer** on loopback; the sim listens on the rendezvous endpoint and
  the others connect there, then reach each other directly (gossip); multicast scouting off.
* several hosts (``--topology``, services.topology): a **router** per host (services.router), the routers
  connected to each other by static endpoints; each service a **client** of its own host's router; multicast and
  gossip scouting off, so nothing is discovered that the topology does not name.
"""

from __future__ import annotations

import json

import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
"""The sim service listens here by default and the other services connect to it; peers then find each other
through it (gossip) with multicast scouting off. Loopback only."""
MODES = ("peer", "client", "router")


def session_config(mode: str = "peer", connect: str = "", listen: str = "", file: str = "") -> zenoh.Config:
    """A session's configuration: ``file`` (a Zenoh JSON5 file) if given, else the layout's defaults for ``mode``;
    ``connect`` and ``listen`` (comma-separated endpoints) on top. A peer with no listen endpoint listens on an
    ephemeral loopback port; a client never listens."""
    if mode not in MODES:
        raise ValueError(f"zenoh mode {mode!r} unknown; valid: {list(MODES)}")
    conf = zenoh.Config.from_file(file) if file else zenoh.Config()
    if not file:
        conf.insert_json5("mode", json.dumps(mode))
        conf.insert_json5("scouting/multicast/enabled", "false")
        if mode != "peer":
            conf.insert_json5("scouting/gossip/enabled", "false")  # routes come from the topology's endpoints only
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
    return conf
