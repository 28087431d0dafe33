"""One real machine's share of a topology: the commands that start its Zenoh router and its services, or run them.

    python -m services.deploy topologies/lab.toml --host compute --certs certs/          # print them
    python -m services.deploy topologies/lab.toml --host compute --certs certs/ --run    # run them here

The commands are the ones ``--topology`` runs in network namespaces (services.stack builds both), minus the
namespace: the router listens on the host's ``address``, the services are its clients over mutual TLS with the
identities in ``--certs`` (``make certs TOPOLOGY=...``; each host needs only its own files, listed by this command).
Episodes are then driven from anywhere that reaches the sim host's router: ``python -m services.run_stack
--topology FILE --attach certs/``. docs/deploy.md has the whole walk-through.
"""

from __future__ import annotations

import argparse
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

from .common import stop_process
from .stack import StackSpec, wait_port
from .topology import ROUTER_PORT, Host, Topology, TopologyError, load

ROUTER_START_S = 20.0
MAVLINK_PORT = 14640
"""The vehicle's MAVLink port on the companion host (and the next one, for a swapped-in flight control)."""


def host_commands(topology: Topology, host: Host, certs: Path, ns: str = "aion", mavlink_port: int = MAVLINK_PORT,
                  extra: dict[str, list[str]] | None = None) -> dict[str, list[str]]:
    """Process name -> argv for ``host``: its router first, then its services (services.stack's own argv)."""
    spec = StackSpec(ns=ns, topology=topology, pki=certs, mavlink_port=mavlink_port, mavlink_swap_port=mavlink_port + 1, extra=extra or {})
    router = f"router-{topology.hosts.index(host) + 1}"
    return {router: spec.argv("router", router), **{f"{role}-1": spec.argv(role) for role in host.services}}


def files_needed(topology: Topology, host: Host) -> list[str]:
    """The certificate folder's files this host needs: the CA, its router's and its services' identities, the routers'
    dictionary, and the MAVLink signing key where an end of the vehicle link runs."""
    router = f"router-{topology.hosts.index(host) + 1}"
    signing = ["mavlink.key"] if {"sim", "flight_control"} & set(host.services) else []
    return ["ca.pem", "users.txt", *signing, *(f"{i}.{ext}" for i in (router, *host.services) for ext in ("pem", "key", "password"))]


def run(commands: dict[str, list[str]], logs: Path, host: Host) -> int:
    """Start each command (the router first, listening before the services), watch them; Ctrl-C stops all (130);
    one that exits is named with the end of its log and the rest are stopped (3)."""
    logs.mkdir(parents=True, exist_ok=True)
    procs: dict[str, subprocess.Popen] = {}
    stop = {"sig": 0}
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda s, _f: stop.update(sig=s))
    try:
        for name, argv in commands.items():
            with open(logs / f"{name}.log", "ab") as log:
                procs[name] = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
            if name.startswith("router"):
                wait_port(ROUTER_PORT, ROUTER_START_S, procs[name], host.address, name)
            print(f"{name} started (pid {procs[name].pid}), log {logs / f'{name}.log'}", flush=True)
        while not stop["sig"]:
            for name, p in procs.items():
                if p.poll() is not None:
                    tail = (logs / f"{name}.log").read_text(errors="replace").splitlines()[-8:]
                    print(f"{name} exited with {p.returncode}; the end of its log:\n" + "\n".join(tail), flush=True)
                    return 3
            time.sleep(0.5)
        return 130
    finally:
        for p in reversed(list(procs.values())):
            stop_process(p)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.deploy", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("topology", type=Path, help="the topology file, with each host's real address (hosts.<name>.address)")
    ap.add_argument("--host", required=True, help="which of its hosts this machine is")
    ap.add_argument("--certs", type=Path, default=Path("certs"), help="the certificate folder (make certs; default %(default)s)")
    ap.add_argument("--ns", default="aion", help="the Zenoh key namespace, the same on every host and for the driver (default %(default)s)")
    ap.add_argument("--mavlink-port", type=int, default=MAVLINK_PORT, help="UDP port of the vehicle's MAVLink on the companion host "
                    "(and the next one; default %(default)s)")
    ap.add_argument("--service-args", action="append", default=[], metavar="ROLE=ARGS",
                    help="more flags for one service, e.g. policy='--impl scripted' (repeatable)")
    ap.add_argument("--run", action="store_true", help="run the commands here instead of printing them")
    ap.add_argument("--logs", type=Path, default=Path("runs/deploy"), help="with --run: one log per process (default %(default)s)")
    args = ap.parse_args(argv)
    try:
        topology = load(args.topology)
    except TopologyError as e:
        ap.error(str(e))
    host = next((h for h in topology.hosts if h.name == args.host), None)
    if host is None:
        ap.error(f"--host {args.host!r} unknown; valid: {[h.name for h in topology.hosts]}")
    missing = [f for f in files_needed(topology, host) if not (args.certs / f).is_file()]
    if args.run and missing:
        ap.error(f"--certs {args.certs}: no {missing[0]} (make certs TOPOLOGY={args.topology} on one machine, then copy each host its files)")
    extra: dict[str, list[str]] = {}
    for item in args.service_args:
        role, _, flags = item.partition("=")
        if role not in host.services:
            ap.error(f"--service-args {item!r}: {role!r} does not run on {host.name}; valid: {list(host.services)}")
        extra.setdefault(role, []).extend(shlex.split(flags))
    commands = host_commands(topology, host, args.certs, args.ns, args.mavlink_port, extra)
    if args.run:
        return run(commands, args.logs, host)
    print(f"# {host.name} ({host.address}): needs from {args.certs}/: {' '.join(files_needed(topology, host))}")
    print(f"# let the other hosts' routers{' and the driver' if 'sim' in host.services else ''} reach TCP {ROUTER_PORT} here"
          + (f"; the sim host, UDP {args.mavlink_port}-{args.mavlink_port + 1}" if "flight_control" in host.services else ""))
    for name, cmd in commands.items():
        print(f"# {name}\n" + shlex.join(["python" if a == sys.executable else a for a in cmd]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
