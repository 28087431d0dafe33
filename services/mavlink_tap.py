"""A UDP relay in front of mavsdk_server that keeps a copy of every MAVLink frame it passes, both ways.

MAVSDK's traffic never leaves mavsdk_server, so flight control's ``--tap-mavlink`` on the mavsdk backend listens
where the vehicle sends (the ``--mavlink-url`` port) and relays each datagram unchanged to mavsdk_server on a
loopback port of its own, and each reply back to where the vehicle last sent from. The frames are parsed with
pymavlink for the recording only; a datagram is forwarded whether or not it parses.
"""

from __future__ import annotations

import logging
import select
import socket
import threading
import time
from collections import deque
from typing import NamedTuple

from pymavlink.dialects.v20 import common as mavlink2

from .common import free_port

log = logging.getLogger("aion.flight.tap")
TAPPED_MAX = 4096
"""Frames kept between two drains (flight control drains them every loop): the oldest go first."""


class Tapped(NamedTuple):
    """One MAVLink frame a link sent or read."""

    direction: str
    """tx: to the vehicle; rx: from it."""
    name: str
    wall_ns: int
    data: bytes


def _parser() -> mavlink2.MAVLink:
    p = mavlink2.MAVLink(None)
    p.robust_parsing = True
    return p


class MavlinkTap:
    """Vehicle <-> this relay <-> mavsdk_server (``inner_url``). ``tapped`` holds a Tapped per frame,
    "rx" for what the vehicle sent, "tx" for what MAVSDK sent, as PymavlinkLink.tapped does."""

    def __init__(self, url: str) -> None:
        host, _, port = url.removeprefix("udpin://").rpartition(":")
        self.outer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.outer.bind((host, int(port)))
        self.inner = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.inner.bind(("127.0.0.1", 0))
        self.mavsdk_addr = ("127.0.0.1", free_port(socket.SOCK_DGRAM))  # mavsdk_server binds it
        self.inner_url = f"udpin://{self.mavsdk_addr[0]}:{self.mavsdk_addr[1]}"
        self.vehicle_addr: tuple[str, int] | None = None
        self.tapped: deque[Tapped] = deque(maxlen=TAPPED_MAX)
        self.forwarded = {"rx": 0, "tx": 0}
        self._parsers = {"rx": _parser(), "tx": _parser()}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="mavlink-tap", daemon=True)
        self._thread.start()

    def _keep(self, direction: str, data: bytes) -> None:
        t_ns = time.time_ns()
        for m in self._parsers[direction].parse_buffer(data) or []:
            if m.get_type() != "BAD_DATA":
                self.tapped.append(Tapped(direction, m.get_type(), t_ns, bytes(m.get_msgbuf())))

    def _run(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self.outer, self.inner], [], [], 0.2)
            for sock in ready:
                try:
                    data, addr = sock.recvfrom(65535)
                except OSError:
                    continue
                if sock is self.outer:
                    self.vehicle_addr = addr
                    self._send(self.inner, data, self.mavsdk_addr, "rx")
                elif self.vehicle_addr is not None:
                    self._send(self.outer, data, self.vehicle_addr, "tx")

    def _send(self, sock: socket.socket, data: bytes, addr: tuple[str, int], direction: str) -> None:
        try:
            sock.sendto(data, addr)
        except OSError as e:  # mavsdk_server not up yet, or the vehicle gone: UDP drops, as the wire would
            log.debug("tap: %s datagram not relayed: %s", direction, e)
            return
        self.forwarded[direction] += 1
        self._keep(direction, data)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.outer.close()
        self.inner.close()
