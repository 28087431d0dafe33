"""A host's network link with delay, jitter, loss and a bandwidth cap: netem in userspace, for kernels without it.

    python -m services.wire --outer aionv123x1 --inner aionp123x1 --delay-ms 50 --loss-pct 10 [--stats FILE]

It makes two TAP devices and carries every Ethernet frame between them, each way on its own: a frame read on
one is dropped with probability ``loss_pct`` (Bernoulli, as netem's ``loss``), else written on the other
``delay_ms`` later (plus Gaussian ``jitter_ms``, never reordering) and no sooner than ``bandwidth_mbit`` lets
the frames before it through. services.topology puts one end in the host's namespace as its eth0 and the other
on the bridge, where a plain host has a veth pair, so everything the host sends or receives crosses it: Zenoh's
TCP (whose own retransmissions recover a loss, as on a real link) and MAVLink's UDP (where a loss is lost). The
frames pass unread, TLS included. Counts go to ``--stats`` (JSON, rewritten every second and at exit).
"""

from __future__ import annotations

import argparse
import fcntl
import json
import logging
import os
import random
import signal
import struct
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

from agents.cli import float_in

log = logging.getLogger("aion.wire")
TUNSETIFF = 0x400454CA
IFF_TAP, IFF_NO_PI = 0x0002, 0x1000
FRAME_MAX = 65536
ETHERNET_OVERHEAD_BYTES = 24
"""Preamble, frame check and inter-frame gap: what a frame costs a capped link beyond the bytes read."""


def open_tap(name: str) -> int:
    """A new TAP device ``name`` in this namespace, its file descriptor; it lives while the descriptor is open."""
    if len(name) > 15:
        raise ValueError(f"tap name {name!r} is longer than 15 characters")
    fd = os.open("/dev/net/tun", os.O_RDWR)
    try:
        fcntl.ioctl(fd, TUNSETIFF, struct.pack("16sH", name.encode(), IFF_TAP | IFF_NO_PI))
    except OSError:
        os.close(fd)
        raise
    return fd


@dataclass
class Conditions:
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    loss_pct: float = 0.0
    bandwidth_mbit: float = 0.0


@dataclass
class Direction:
    """One way across the link: decides each frame's fate and release time, then writes it in order."""

    name: str
    conditions: Conditions
    rng: random.Random
    frames: int = 0
    octets: int = 0
    dropped: int = 0
    write_errors: int = 0
    _queue: deque = field(default_factory=deque)
    _ready: threading.Condition = field(default_factory=threading.Condition)
    _last_release: float = 0.0

    def admit(self, frame: bytes, now: float) -> None:
        c = self.conditions
        self.frames += 1
        self.octets += len(frame)
        if c.loss_pct and self.rng.random() * 100.0 < c.loss_pct:
            self.dropped += 1
            return
        t = now + max(0.0, (c.delay_ms + (self.rng.gauss(0.0, c.jitter_ms) if c.jitter_ms else 0.0)) / 1e3)
        if c.bandwidth_mbit:
            t = max(t, self._last_release + (len(frame) + ETHERNET_OVERHEAD_BYTES) * 8 / (c.bandwidth_mbit * 1e6))
        self._last_release = max(t, self._last_release)  # a link never reorders
        with self._ready:
            self._queue.append((self._last_release, frame))
            self._ready.notify()

    def deliver(self, fd: int, stop: threading.Event) -> None:
        while not stop.is_set():
            with self._ready:
                while not self._queue and not stop.is_set():
                    self._ready.wait(0.2)
                if stop.is_set():
                    return
                at, frame = self._queue.popleft()
            if (wait := at - time.monotonic()) > 0:
                time.sleep(wait)
            try:
                os.write(fd, frame)
            except OSError:  # the far end down (ip link set down): the frame is lost, as on a cut cable
                self.write_errors += 1

    def counts(self) -> dict[str, int]:
        return {"frames": self.frames, "bytes": self.octets, "dropped": self.dropped, "write_errors": self.write_errors}


def _read(fd: int, direction: Direction, stop: threading.Event) -> None:
    while not stop.is_set():
        try:
            frame = os.read(fd, FRAME_MAX)
        except OSError:
            if stop.is_set():
                return
            time.sleep(0.05)  # the device down for a moment: nothing to read until it is up again
            continue
        direction.admit(frame, time.monotonic())


def write_stats(path: Path, conditions: Conditions, ways: list[Direction]) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps({"conditions": vars(conditions), **{d.name: d.counts() for d in ways}}))
    os.replace(tmp, path)


def run(outer: str, inner: str, conditions: Conditions, seed: int, stats: Path | None) -> None:
    fds = {"outer": open_tap(outer), "inner": open_tap(inner)}
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    # "out": what the host sends (read on its inner end), "in": what reaches it from the bridge.
    ways = [Direction("out", conditions, random.Random(seed)), Direction("in", conditions, random.Random(seed + 1))]
    src = {"out": fds["inner"], "in": fds["outer"]}
    dst = {"out": fds["outer"], "in": fds["inner"]}
    threads = [threading.Thread(target=_read, args=(src[d.name], d, stop), daemon=True, name=f"read-{d.name}") for d in ways]
    threads += [threading.Thread(target=d.deliver, args=(dst[d.name], stop), daemon=True, name=f"deliver-{d.name}") for d in ways]
    for t in threads:
        t.start()
    print(f"wire ready: {inner} <-> {outer}, {describe(conditions)}", flush=True)
    while not stop.wait(1.0):
        if stats is not None:
            write_stats(stats, conditions, ways)
    if stats is not None:
        write_stats(stats, conditions, ways)
    log.info("wire %s: %s", outer, "; ".join(f"{d.name} {d.counts()}" for d in ways))
    for fd in fds.values():
        os.close(fd)


def describe(c: Conditions) -> str:
    parts = [f"delay {c.delay_ms:g} ms" if c.delay_ms else "", f"jitter {c.jitter_ms:g} ms" if c.jitter_ms else "",
             f"loss {c.loss_pct:g} %" if c.loss_pct else "", f"{c.bandwidth_mbit:g} Mbit/s" if c.bandwidth_mbit else ""]
    return ", ".join(p for p in parts if p) or "no conditions"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.wire", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--outer", required=True, help="the TAP device left in this namespace (services.topology puts it on the bridge)")
    ap.add_argument("--inner", required=True, help="the TAP device that becomes the host's eth0 (services.topology moves it)")
    ap.add_argument("--delay-ms", type=float_in(0.0, 5000.0, "ms"), default=0.0, help="one-way delay, each way (default %(default)s)")
    ap.add_argument("--jitter-ms", type=float_in(0.0, 1000.0, "ms"), default=0.0, help="std of the delay's Gaussian jitter (default %(default)s)")
    ap.add_argument("--loss-pct", type=float_in(0.0, 50.0, "%"), default=0.0, help="frames dropped at random, each way (default %(default)s)")
    ap.add_argument("--bandwidth-mbit", type=float_in(0.0, 100_000.0, "Mbit/s"), default=0.0, help="cap each way; 0: none (default)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the loss and the jitter (default %(default)s)")
    ap.add_argument("--stats", type=Path, default=None, help="JSON file of the counts per direction (default: none)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s wire %(levelname)s %(message)s")
    try:
        run(args.outer, args.inner, Conditions(args.delay_ms, args.jitter_ms, args.loss_pct, args.bandwidth_mbit), args.seed, args.stats)
    except OSError as e:
        ap.error(f"cannot make TAP devices {args.outer!r}/{args.inner!r}: {e} (needs root and /dev/net/tun)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
