"""Offboard control through MAVSDK-Python 4.x (``mavsdk.asyncio``, Offboard ``set_velocity_body``).

Same interface as flight_control.PymavlinkLink. MAVSDK's asyncio API runs in
its own event loop on a background thread; flight control's loop calls in
with run_coroutine_threadsafe and never blocks on it.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import threading
from typing import Any

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action.action import ActionAsync
from mavsdk.asyncio.plugins.mavlink_direct.mavlink_direct import MavlinkDirectAsync, MavlinkMessage
from mavsdk.asyncio.plugins.offboard.offboard import OffboardAsync, VelocityBodyYawspeed
from mavsdk.asyncio.plugins.telemetry.telemetry import FlightMode, TelemetryAsync

from aion_msgs import ObstacleDistance

from .mavlink_tap import MavlinkTap

log = logging.getLogger("aion.flight.mavsdk")


class MavsdkLink:
    def __init__(self, url: str, tap: bool = False) -> None:
        self.url = url  # udpin://host:port, MAVSDK's own syntax
        self._tap = MavlinkTap(url) if tap else None
        """With tap, the vehicle's port is the relay's (services.mavlink_tap) and mavsdk_server listens behind it."""
        self.tapped = self._tap.tapped if self._tap is not None else None
        """As PymavlinkLink.tapped: a Tapped per frame since the last drain, with tap only."""
        self.armed = False
        self.offboard = False
        self.connected = False
        self._have_setpoint = False
        self.pose_ned: tuple[float, float, float, float] | None = None
        """As PymavlinkLink.pose_ned: north, east, down (m), yaw (rad, clockwise from north)."""
        self.velocity_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.pose_count = 0
        self._yaw_rad: float | None = None
        self._busy: set[str] = set()
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, name="mavsdk", daemon=True)
        self.thread.start()
        self._submit(self._connect(), "connect")

    def _submit(self, coro: Any, tag: str | None = None) -> None:
        if tag is not None:
            if tag in self._busy:
                coro.close()
                return
            self._busy.add(tag)
        fut = asyncio.run_coroutine_threadsafe(coro, self.loop)

        def done(f: Any) -> None:
            if tag is not None:
                self._busy.discard(tag)
            if not f.cancelled() and f.exception() is not None:
                log.warning("mavsdk %s failed: %s", tag or "call", f.exception())

        fut.add_done_callback(done)

    async def _connect(self) -> None:
        self.mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER))
        await self.mavsdk.add_any_connection(self._tap.inner_url if self._tap is not None else self.url)
        system = None
        while system is None:
            system = await self.mavsdk.first_autopilot(timeout_s=3.0)
        self.action = ActionAsync(system)
        self.offb = OffboardAsync(system)
        self.telemetry = TelemetryAsync(system)
        self.direct = MavlinkDirectAsync(system)
        self.connected = True
        log.info("MAVSDK found an autopilot on %s", self.url)
        self._tasks = [asyncio.ensure_future(w()) for w in (self._watch_armed, self._watch_mode, self._watch_yaw, self._watch_position)]

    async def _watch_armed(self) -> None:
        async for armed in self.telemetry.subscribe_armed():
            self.armed = bool(armed)

    async def _watch_mode(self) -> None:
        async for mode in self.telemetry.subscribe_flight_mode():
            self.offboard = mode == FlightMode.OFFBOARD

    async def _watch_yaw(self) -> None:
        async for att in self.telemetry.subscribe_attitude_euler():
            self._yaw_rad = math.radians(att.yaw_deg)

    async def _watch_position(self) -> None:
        async for pv in self.telemetry.subscribe_position_velocity_ned():
            if self._yaw_rad is not None:
                p, v = pv.position, pv.velocity
                self.pose_ned = (p.north_m, p.east_m, p.down_m, self._yaw_rad)
                self.velocity_ned = (v.north_m_s, v.east_m_s, v.down_m_s)
                self.pose_count += 1

    def poll(self) -> None:
        """State arrives through MAVSDK's subscriptions; nothing to read here."""

    def send_velocity_body(self, forward_m_s: float, left_m_s: float, up_m_s: float, yaw_rate_rad_s: float) -> None:
        if not self.connected:
            return
        sp = VelocityBodyYawspeed(forward_m_s, -left_m_s, -up_m_s, -math.degrees(yaw_rate_rad_s))
        self._have_setpoint = True
        self._submit(self.offb.set_velocity_body(sp))

    def send_obstacle_distance(self, scan: ObstacleDistance) -> None:
        """OBSTACLE_DISTANCE through MAVSDK's MavlinkDirect plugin (MAVSDK has no typed sender for it)."""
        if not self.connected:
            return
        fields = {"time_usec": scan.frame_stamp_ns // 1000, "sensor_type": 4, "distances": [int(d) for d in scan.distances_cm], "increment": 0,
                  "min_distance": scan.min_distance_cm, "max_distance": scan.max_distance_cm, "increment_f": scan.increment_deg,
                  "angle_offset": scan.angle_offset_deg, "frame": 12}  # MAV_DISTANCE_SENSOR_UNKNOWN, MAV_FRAME_BODY_FRD
        msg = MavlinkMessage(message_name="OBSTACLE_DISTANCE", system_id=0, component_id=0, target_system_id=1, target_component_id=1,
                             fields_json=json.dumps(fields))
        self._submit(self.direct.send_message(msg), "obstacle_distance")

    def arm(self) -> None:
        if self.connected:
            self._submit(self.action.arm(), "arm")

    def start_offboard(self) -> None:
        if self.connected and self._have_setpoint:  # MAVSDK needs one setpoint before start()
            self._submit(self.offb.start(), "offboard")

    def close(self) -> None:
        async def shutdown() -> None:
            for t in getattr(self, "_tasks", []):
                t.cancel()
            if hasattr(self, "mavsdk"):
                destroy = getattr(self.mavsdk, "destroy", None)
                if destroy is not None:
                    res = destroy()
                    if asyncio.iscoroutine(res):
                        await res

        try:
            asyncio.run_coroutine_threadsafe(shutdown(), self.loop).result(timeout=5)
        except Exception:  # closing must not raise
            pass
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(timeout=5)
        if self._tap is not None:
            self._tap.close()
