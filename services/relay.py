"""A TCP relay that delays what crosses it: a topology's link conditions where the kernel has no netem.

    python -m services.relay --listen 10.213.0.2:7448 --to 10.213.0.2:7447 --delay-ms 50 [--jitter-ms 5] [--bandwidth-mbit 20]

Each byte read on one side is written on the other ``delay_ms`` later (plus Gaussian jitter, never reordering:
TCP is a stream), in both directions, each side's output paced to ``bandwidth_mbit`` if given. It runs inside the
delayed host's namespace in front of that host's router (services.topology), so the TLS the routers speak passes
through it untouched and unread. Loss is not emulated here: over TCP a lost segment is a retransmission, i.e. more
delay, which ``jitter_ms`` stands for.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import random
import signal
import time

from agents.cli import float_in

log = logging.getLogger("aion.relay")
CHUNK = 65536


def _hostport(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError(f"{text!r} must be host:port with a port in 1..65535")
    return host, int(port)


class Link:
    """One direction of one connection: reads, holds each chunk until its release time, writes in order."""

    def __init__(self, delay_s: float, jitter_s: float, bytes_per_s: float, rng: random.Random) -> None:
        self.delay_s, self.jitter_s, self.bytes_per_s, self.rng = delay_s, jitter_s, bytes_per_s, rng
        self._last_release = 0.0

    def release_at(self, now: float, size: int) -> float:
        t = now + max(0.0, self.delay_s + (self.rng.gauss(0.0, self.jitter_s) if self.jitter_s else 0.0))
        if self.bytes_per_s:
            t = max(t, self._last_release + size / self.bytes_per_s)
        self._last_release = max(t, self._last_release)  # a stream never reorders
        return self._last_release

    async def pump(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        queue: asyncio.Queue[tuple[float, bytes]] = asyncio.Queue()

        async def send() -> None:
            while True:
                at, data = await queue.get()
                if not data:
                    break
                if (wait := at - time.monotonic()) > 0:
                    await asyncio.sleep(wait)
                writer.write(data)
                await writer.drain()

        sender = asyncio.create_task(send())
        try:
            while data := await reader.read(CHUNK):
                queue.put_nowait((self.release_at(time.monotonic(), len(data)), data))
        except (ConnectionError, OSError):
            pass
        queue.put_nowait((0.0, b""))
        try:
            await sender
        except (ConnectionError, OSError):
            pass
        finally:
            writer.close()


async def serve(listen: tuple[str, int], to: tuple[str, int], delay_ms: float, jitter_ms: float, bandwidth_mbit: float, seed: int) -> None:
    rng = random.Random(seed)
    bps = bandwidth_mbit * 1e6 / 8

    async def handle(client_r: asyncio.StreamReader, client_w: asyncio.StreamWriter) -> None:
        try:
            server_r, server_w = await asyncio.open_connection(*to)
        except OSError as e:
            log.warning("relay: %s:%d unreachable (%s); dropping the connection", *to, e)
            client_w.close()
            return
        up, down = Link(delay_ms / 1e3, jitter_ms / 1e3, bps, rng), Link(delay_ms / 1e3, jitter_ms / 1e3, bps, rng)
        await asyncio.gather(up.pump(client_r, server_w), down.pump(server_r, client_w))

    server = await asyncio.start_server(handle, *listen)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    log.info("relay %s:%d -> %s:%d, delay %.1f ms, jitter %.1f ms, %s", *listen, *to, delay_ms, jitter_ms,
             f"{bandwidth_mbit:g} Mbit/s" if bandwidth_mbit else "no bandwidth cap")
    async with server:
        await stop.wait()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.relay", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--listen", type=_hostport, required=True, help="host:port to accept connections on")
    ap.add_argument("--to", type=_hostport, required=True, help="host:port every connection is relayed to")
    ap.add_argument("--delay-ms", type=float_in(0.0, 5000.0, "ms"), default=0.0, help="one-way delay each way (default %(default)s)")
    ap.add_argument("--jitter-ms", type=float_in(0.0, 1000.0, "ms"), default=0.0, help="std of the delay's Gaussian jitter (default %(default)s)")
    ap.add_argument("--bandwidth-mbit", type=float_in(0.0, 100_000.0, "Mbit/s"), default=0.0, help="cap each way; 0: none (default)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the jitter (default %(default)s)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s relay %(levelname)s %(message)s")
    asyncio.run(serve(args.listen, args.to, args.delay_ms, args.jitter_ms, args.bandwidth_mbit, args.seed))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
