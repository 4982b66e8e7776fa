"""A user-space network impairment relay: delay, jitter, loss and partitions between swarm processes.

This machine's kernel has no ``tc netem``, so links between processes (in network namespaces of their own,
or on one host) are impaired by relaying them: each :class:`Route` listens on an address and forwards to a
target, over UDP or TCP, in both directions.

* **UDP** (datagrams, as Zenoh's ``udp/`` links): each datagram is dropped with probability ``loss`` and
  otherwise delivered after a uniform random delay in ``delay``, but never before the datagram sent
  before it on the same flow (one client, one direction): the delay varies as a path's queue does, and
  the order is kept. (Independent delays per datagram would reorder datagrams sent 20 ms apart; Zenoh's
  UDP sessions did not survive that here — with 20–40 ms of independent jitter and no loss, an agent
  stayed deaf to the world for the whole run, 2 runs of 2 — where real single-path links rarely
  reorder.) Each client of a route gets an upstream socket of its own, so the target sees one peer per
  client.
* **TCP** (a byte stream, as Zenoh's reliable ``tcp/`` links): bytes keep their order; each chunk read is
  delivered after the delay, and with probability ``loss`` a chunk waits ``tcp_resend_s`` more — what a
  lost segment costs a real TCP connection (its retransmission timeout), stalling everything after it.
* **Partition**: while a tag is partitioned — a route's ``tag`` (its listener), or the tag of the host a
  client connects from — its UDP datagrams are dropped and its TCP bytes held back until the partition
  ends (TCP resends them then).

Run ``python -m rotorswarm.swarm.netem ROUTES.json`` (``--help``); the routes file is
``{"routes": [{"proto", "listen": [host, port], "target": [host, port], "tag"}, ...], "hosts": {ip: tag}}``
(or just the list of routes). Partitions are set by writing
``{"partition": [tag, ...]}`` to the ``--control`` file (read every 20 ms). The relay prints ``ready``
once every route listens, and counts what it relayed and dropped per route in ``--stats`` on exit.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import random
import signal
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

TCP_RESEND_S = 0.2  # what a lost segment costs a TCP stream (Linux's minimum retransmission timeout)
MAX_DATAGRAM = 65535


@dataclass(frozen=True)
class Route:
    """One relayed link: clients reach ``listen`` and are forwarded to ``target``."""

    proto: str  # "udp" or "tcp"
    listen: tuple[str, int]
    target: tuple[str, int]
    tag: str = ""

    def __post_init__(self) -> None:
        if self.proto not in ("udp", "tcp"):
            raise ValueError(f"route proto must be udp or tcp, got {self.proto!r}")


class Impairment:
    """The shared state of the relay: delay, loss, partitions, counters."""

    def __init__(self, delay: tuple[float, float], loss: float, seed: int = 0) -> None:
        if not (0 <= delay[0] <= delay[1] <= 10 and 0 <= loss < 1):
            raise ValueError(f"delay must be 0 ≤ lo ≤ hi ≤ 10 s and loss in [0, 1), got {delay}, {loss}")
        self.delay, self.loss = delay, loss
        self.rng = random.Random(seed)
        self.partitioned: set[str] = set()
        self.hosts: dict[str, str] = {}  # client ip → tag
        self.counts: Counter[str] = Counter()

    def cut(self, route: Route, client_ip: str) -> bool:
        """Whether traffic of ``route`` from or to the client at ``client_ip`` is partitioned now."""
        return bool(self.partitioned) and (
            route.tag in self.partitioned or self.hosts.get(client_ip, "") in self.partitioned
        )

    def lag(self) -> float:
        return self.rng.uniform(*self.delay)

    def lost(self) -> bool:
        return self.loss > 0 and self.rng.random() < self.loss


class _UdpClient(asyncio.DatagramProtocol):
    """The upstream socket of one client of a UDP route: replies go back to that client."""

    def __init__(self, route: _UdpRoute, client: tuple[str, int]) -> None:
        self.route, self.client = route, client
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr) -> None:
        self.route.forward(data, self.route.transport, self.client, "back")


class _UdpRoute(asyncio.DatagramProtocol):
    def __init__(self, route: Route, imp: Impairment, loop: asyncio.AbstractEventLoop) -> None:
        self.route, self.imp, self.loop = route, imp, loop
        self.transport: asyncio.DatagramTransport | None = None
        self.clients: dict[tuple[str, int], _UdpClient] = {}
        self._last: dict[tuple, float] = {}  # (client, way) → when its last datagram is released

    def connection_made(self, transport) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr) -> None:
        client = self.clients.get(addr)
        if client is None:
            client = _UdpClient(self, addr)
            self.clients[addr] = client
            self.loop.create_task(self.loop.create_datagram_endpoint(lambda: client, remote_addr=self.route.target))
        self.forward(data, None, self.route.target, "out", client)

    def forward(self, data: bytes, transport, addr, way: str, client: _UdpClient | None = None) -> None:
        tag = f"{self.route.tag or self.route.listen}:{way}"
        if self.imp.cut(self.route, (addr if client is None else client.client)[0]):
            self.imp.counts[f"{tag}:partitioned"] += 1
            return
        if self.imp.lost():
            self.imp.counts[f"{tag}:lost"] += 1
            return
        self.imp.counts[f"{tag}:sent"] += 1
        self.imp.counts[f"{tag}:sent:{(addr if client is None else client.client)[0]}"] += 1

        def send() -> None:
            t = transport if client is None else client.transport
            if t is None:  # a new client's upstream socket is still being opened
                self.loop.call_later(0.001, send)
            elif not t.is_closing():
                t.sendto(data, None if client is not None else addr)

        flow = (addr if client is None else client.client, way)
        release = max(self._last.get(flow, 0.0), self.loop.time() + self.imp.lag())  # a flow keeps its order
        self._last[flow] = release
        self.loop.call_at(release, send)


async def _pump(
    reader: asyncio.StreamReader, writer: asyncio.StreamWriter, route: Route, imp: Impairment, way: str, client: str
):
    """Copy one direction of a TCP stream, in order, each chunk after the delay (and a resend's wait)."""
    loop = asyncio.get_running_loop()
    queue: asyncio.Queue[tuple[float, bytes]] = asyncio.Queue()
    tag = f"{route.tag or route.listen}:{way}"

    async def deliver() -> None:
        while True:
            release, data = await queue.get()
            while True:  # held back while partitioned, then in order
                wait = release - loop.time()
                if imp.cut(route, client):
                    wait = max(wait, 0.02)
                elif wait <= 0:
                    break
                await asyncio.sleep(wait)
            if not data:
                writer.close()
                return
            writer.write(data)
            await writer.drain()

    task = loop.create_task(deliver())
    last = 0.0
    try:
        while True:
            data = await reader.read(65536)
            release = loop.time() + imp.lag()
            if data and imp.lost():
                release += TCP_RESEND_S
                imp.counts[f"{tag}:resent"] += 1
            last = max(last, release)  # a stream keeps its order
            imp.counts[f"{tag}:chunks"] += 1
            await queue.put((last, data))
            if not data:
                break
        await task
    except (ConnectionError, asyncio.CancelledError):
        task.cancel()
        writer.close()


async def _serve(routes: list[Route], imp: Impairment, control: Path | None, ready) -> None:
    loop = asyncio.get_running_loop()
    for r in routes:
        if r.proto == "udp":
            await loop.create_datagram_endpoint(lambda r=r: _UdpRoute(r, imp, loop), local_addr=r.listen)
        else:

            async def handle(reader, writer, r=r) -> None:
                try:
                    up_reader, up_writer = await asyncio.open_connection(*r.target)
                except OSError:
                    writer.close()
                    return
                ip = writer.get_extra_info("peername")[0]
                await asyncio.gather(
                    _pump(reader, up_writer, r, imp, "out", ip), _pump(up_reader, writer, r, imp, "back", ip)
                )

            await asyncio.start_server(handle, *r.listen)
    ready()
    while True:
        if control is not None and control.exists():
            try:
                imp.partitioned = set(json.loads(control.read_text() or "{}").get("partition", []))
            except (json.JSONDecodeError, OSError, AttributeError):
                pass  # a file being written: read it again next time
        await asyncio.sleep(0.02)


def load_routes(path: str | Path) -> tuple[list[Route], dict[str, str]]:
    """The routes and the client hosts' tags of a routes file."""
    data = json.loads(Path(path).read_text())
    items, hosts = (data, {}) if isinstance(data, list) else (data["routes"], dict(data.get("hosts", {})))
    routes = [
        Route(
            r["proto"], (r["listen"][0], int(r["listen"][1])), (r["target"][0], int(r["target"][1])), r.get("tag", "")
        )
        for r in items
    ]
    return routes, hosts


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m rotorswarm.swarm.netem", description=__doc__.split("\n\n")[0])
    ap.add_argument("routes", help="JSON list of {proto, listen: [host, port], target: [host, port], tag}")
    ap.add_argument("--delay", nargs=2, type=float, default=(0.0, 0.0), metavar=("MIN_S", "MAX_S"))
    ap.add_argument("--loss", type=float, default=0.0, help="probability a datagram is lost (a TCP chunk resent)")
    ap.add_argument("--control", type=Path, help='file with {"partition": [tag, ...]}, read every 20 ms')
    ap.add_argument("--stats", type=Path, help="write the counts here (JSON) on exit")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    imp = Impairment(tuple(args.delay), args.loss, args.seed)
    routes, imp.hosts = load_routes(args.routes)
    loop = asyncio.new_event_loop()
    stop = loop.create_future()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, lambda: stop.done() or stop.set_result(None))
    serve = loop.create_task(_serve(routes, imp, args.control, lambda: print("ready", flush=True)))
    try:
        loop.run_until_complete(asyncio.wait([serve, stop], return_when=asyncio.FIRST_COMPLETED))
    finally:
        if args.stats is not None:
            args.stats.write_text(json.dumps(dict(imp.counts), indent=1, sort_keys=True))
        serve.cancel()
        loop.run_until_complete(asyncio.gather(serve, return_exceptions=True))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
