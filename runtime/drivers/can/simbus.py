"""The simulated CAN bus: a socketcand-protocol server that joins its clients into one software bus.

These machines have no AF_CAN, so frames travel between processes over TCP on loopback. The
server speaks the socketcand protocol (https://github.com/linux-can/socketcand, doc/protocol.md),
so its clients are python-can's own ``socketcand`` interface: the CAN driver, the simulated ECU and
python-can's CLI tools open it with ``interface="socketcand"`` and ``host``/``port`` options, and
the very same client code can talk to a real socketcand daemon serving a vehicle's can0. Each
channel name (``vcan0`` by default) is one bus: a frame sent by one client reaches every other
client in raw mode on that channel, like frames between sockets on a vcan (a sender does not see
its own frames, as with CAN_RAW_RECV_OWN_MSGS off). Frames are stamped on arrival (``time.time()``),
as socketcand stamps them with the kernel's receive time.

Supported commands: ``open``, ``rawmode``, ``bcmmode`` (back to no frames), ``send``, ``echo``.
Broadcast-manager commands (``add``, ``subscribe``, ...) are not implemented; python-can uses
raw mode only.

Two deliberate differences from a CAN controller, both for robustness of the test bench:

* A slow or stopped client (SIGSTOP in the chaos tests) never stalls the bus: what is queued for
  it is bounded (32 KiB in the kernel plus 32 KiB in the server, a few hundred frames) and frames
  beyond that are dropped for that client and counted, like a receive FIFO overrun, while the
  other clients keep receiving. A client resuming after a pause still reads a backlog of old
  frames, as it would from a real CAN socket: judge freshness by the frame's stamp (set here on
  arrival), not by the time it was read.
* python-can's client reads the ``< ok >`` of ``rawmode`` with one ``recv`` and fails if a frame
  arrives in the same read (the race SavvyCAN fixed in its own client, PR #495). So frames for a
  client that has just entered raw mode are held for ``raw_grace_s`` (50 ms) and then delivered in
  order: none is lost, and the handshake reply always travels alone.

Run it as ``python -m runtime.drivers.can.simbus --port P`` (``--port 0`` picks a free port; the
chosen one is printed on the first stdout line). SIGTERM or SIGINT stops it cleanly (exit 0).
In-process use: :class:`SimBusThread`.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import re
import signal
import socket
import sys
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

log = logging.getLogger("runtime.simbus")

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 29536  # socketcand's own default port
DEFAULT_CHANNEL = "vcan0"

_RECORD = 64  # bytes per `< frame >` record (a classic frame needs at most 53)
_MAX_TOKEN = 512  # longest command we accept; a real `< send >` is under 60 characters
_SEND = re.compile(r"^send ([0-9A-Fa-f]{1,8}) ([0-9A-Fa-f]{1,2})((?: [0-9A-Fa-f]{1,2})*)$")


@dataclass
class BusStats:
    """Counters of the whole server (read them after `stop`, or from the loop thread)."""

    clients_connected: int = 0
    frames_in: int = 0  # valid `< send >` commands received
    frames_out: int = 0  # frames written to clients
    frames_dropped: int = 0  # frames not delivered to a client whose buffer was full
    invalid_commands: int = 0


@dataclass(eq=False)
class _Client:
    writer: asyncio.StreamWriter
    peer: str
    channel: str | None = None
    raw: bool = False
    holding: bool = False
    pending: list[bytes] = field(default_factory=list)
    dropped: int = 0


def format_frame(arbitration_id: int, is_extended: bool, data: bytes, stamp: float) -> bytes:
    """A socketcand `< frame >` line: id as 3 (standard) or 8 (extended) hex digits, data as %02X.

    Left-padded with spaces to a fixed record of _RECORD bytes. python-can's client reads 1024
    bytes at a time and logs a WARNING for every message split across two reads; records that
    divide 1024 never split, so the nodes' logs stay quiet. Parsers skip text before the `<`.
    """
    ident = f"{arbitration_id:08X}" if is_extended else f"{arbitration_id:03X}"
    line = f"< frame {ident} {stamp:.6f} {data.hex().upper()} >".encode("ascii")
    return line.rjust(_RECORD) if len(line) <= _RECORD else line


def parse_send(command: str) -> tuple[int, bool, bytes] | None:
    """Parse the inside of `< send ID DLC B0 B1 ... >`; None if malformed (wrong DLC, bad id...)."""
    m = _SEND.match(command)
    if m is None:
        return None
    ident, dlc_text, rest = m.groups()
    # socketcand decides the id kind by its length: up to 3 hex digits is an 11-bit id.
    is_extended = len(ident) > 3
    arbitration_id = int(ident, 16)
    if arbitration_id > (0x1FFFFFFF if is_extended else 0x7FF):
        return None
    data = bytes(int(b, 16) for b in rest.split())
    dlc = int(dlc_text, 16)
    if dlc > 8 or dlc != len(data):
        return None
    return arbitration_id, is_extended, data


class SimBusServer:
    """The hub. All state lives in one asyncio loop; no locks."""

    def __init__(
        self,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        channels: Iterable[str] = (DEFAULT_CHANNEL,),
        *,
        max_client_buffer: int = 32 * 1024,
        socket_sndbuf: int = 32 * 1024,
        raw_grace_s: float = 0.05,
    ) -> None:
        self.host = host
        self.port = port
        self.channels = tuple(channels)
        if not self.channels:
            raise ValueError("at least one channel is needed")
        self.max_client_buffer = max_client_buffer
        self.socket_sndbuf = socket_sndbuf
        self.raw_grace_s = raw_grace_s
        self.stats = BusStats()
        self._clients: set[_Client] = set()
        self._server: asyncio.base_events.Server | None = None

    async def start(self) -> int:
        """Bind and listen; returns the port (the chosen one when `port` was 0)."""
        self._server = await asyncio.start_server(self._serve_client, self.host, self.port)
        self.port = self._server.sockets[0].getsockname()[1]
        return self.port

    async def stop(self) -> None:
        """Stop listening and close every client."""
        if self._server is not None:
            self._server.close()
        for client in list(self._clients):
            client.writer.close()
        for client in list(self._clients):
            with contextlib.suppress(Exception):
                await client.writer.wait_closed()
        if self._server is not None:
            await self._server.wait_closed()
            self._server = None

    # -- one client ----------------------------------------------------------------------------

    async def _serve_client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        peer = "{}:{}".format(*writer.get_extra_info("peername")[:2])
        sock = writer.get_extra_info("socket")
        if sock is not None and self.socket_sndbuf > 0:
            # A fixed kernel send buffer (no autotuning to megabytes) keeps what a stalled client
            # can have queued, and so how stale its backlog is when it resumes, bounded.
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.socket_sndbuf)
        client = _Client(writer, peer)
        self._clients.add(client)
        self.stats.clients_connected += 1
        log.debug("client %s connected", peer)
        writer.write(b"< hi >")
        buffer = b""
        try:
            while True:
                chunk = await reader.read(4096)
                if not chunk:
                    break
                buffer += chunk
                buffer = self._consume(client, buffer)
        except (ConnectionError, OSError) as exc:
            log.debug("client %s: %s", peer, exc)
        finally:
            self._clients.discard(client)
            writer.close()
            with contextlib.suppress(Exception):
                await writer.wait_closed()
            if client.channel is not None:
                log.info("client %s left %s (%d frames dropped for it)", peer, client.channel, client.dropped)

    def _consume(self, client: _Client, buffer: bytes) -> bytes:
        """Handle every complete `< ... >` token in `buffer`; return the incomplete rest."""
        while True:
            start = buffer.find(b"<")
            if start < 0:
                return b""  # nothing but noise between tokens
            end = buffer.find(b">", start)
            if end < 0:
                if len(buffer) - start > _MAX_TOKEN:
                    self._invalid(client, "unterminated command")
                    return b""
                return buffer[start:]
            token = buffer[start + 1 : end].decode("ascii", errors="replace").strip()
            buffer = buffer[end + 1 :]
            self._command(client, token)

    def _command(self, client: _Client, token: str) -> None:
        verb = token.split(" ", 1)[0]
        if verb == "send" and client.channel is not None:
            parsed = parse_send(token)
            if parsed is None:
                self._invalid(client, f"malformed {token!r}")
            else:
                self._route(client, *parsed)
        elif verb == "open" and client.channel is None:
            name = token[5:].strip()
            if name in self.channels:
                client.channel = name
                self._reply(client, b"< ok >")
                log.info("client %s opened %s", client.peer, name)
            else:
                self._reply(client, b"< error could not open bus >")
        elif verb == "rawmode" and client.channel is not None:
            self._reply(client, b"< ok >")
            client.raw = True
            if self.raw_grace_s > 0:
                client.holding = True
                asyncio.get_running_loop().call_later(self.raw_grace_s, self._release, client)
        elif verb == "bcmmode" and client.channel is not None:
            client.raw = False
            self._reply(client, b"< ok >")
        elif verb == "echo":
            self._reply(client, b"< echo >")
        else:
            self._invalid(client, f"unsupported {token!r}")
            if not client.raw:  # a raw-mode python-can client would choke on an error line
                self._reply(client, b"< error unknown command >")

    def _reply(self, client: _Client, line: bytes) -> None:
        if not client.writer.is_closing():
            client.writer.write(line)

    def _invalid(self, client: _Client, what: str) -> None:
        self.stats.invalid_commands += 1
        if self.stats.invalid_commands <= 20 or self.stats.invalid_commands % 1000 == 0:  # throttled
            log.warning("client %s: %s (%d invalid so far)", client.peer, what, self.stats.invalid_commands)

    # -- the bus -------------------------------------------------------------------------------

    def _route(self, sender: _Client, arbitration_id: int, is_extended: bool, data: bytes) -> None:
        self.stats.frames_in += 1
        line = format_frame(arbitration_id, is_extended, data, time.time())
        for client in self._clients:
            if client is sender or not client.raw or client.channel != sender.channel:
                continue
            if client.holding:
                if len(client.pending) * len(line) < self.max_client_buffer:
                    client.pending.append(line)
                else:
                    self._drop(client)
            else:
                self._deliver(client, line)

    def _deliver(self, client: _Client, line: bytes) -> None:
        transport = client.writer.transport
        if transport.is_closing():
            return
        if transport.get_write_buffer_size() > self.max_client_buffer:
            self._drop(client)
            return
        client.writer.write(line)
        self.stats.frames_out += 1

    def _drop(self, client: _Client) -> None:
        client.dropped += 1
        self.stats.frames_dropped += 1
        if client.dropped == 1 or client.dropped % 1000 == 0:
            log.warning("client %s is not reading: %d frames dropped for it", client.peer, client.dropped)

    def _release(self, client: _Client) -> None:
        client.holding = False
        pending, client.pending = client.pending, []
        for line in pending:
            self._deliver(client, line)


class SimBusThread:
    """Run a :class:`SimBusServer` on its own event loop in a daemon thread (in-process use).

    ``with SimBusThread() as bus: ... bus.port ...``; leaving the block stops the server.
    """

    def __init__(
        self,
        host: str = DEFAULT_HOST,
        port: int = 0,
        channels: Iterable[str] = (DEFAULT_CHANNEL,),
        *,
        max_client_buffer: int = 32 * 1024,
        socket_sndbuf: int = 32 * 1024,
        raw_grace_s: float = 0.05,
    ) -> None:
        self.server = SimBusServer(
            host,
            port,
            channels,
            max_client_buffer=max_client_buffer,
            socket_sndbuf=socket_sndbuf,
            raw_grace_s=raw_grace_s,
        )
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="simbus", daemon=True)

    @property
    def port(self) -> int:
        return self.server.port

    def start(self) -> SimBusThread:
        self._thread.start()
        asyncio.run_coroutine_threadsafe(self.server.start(), self._loop).result(timeout=5.0)
        return self

    def stop(self) -> None:
        if not self._thread.is_alive():
            return
        asyncio.run_coroutine_threadsafe(self.server.stop(), self._loop).result(timeout=5.0)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(timeout=5.0)
        self._loop.close()

    def __enter__(self) -> SimBusThread:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


async def serve(host: str, port: int, channels: Sequence[str]) -> BusStats:
    """Serve until SIGTERM or SIGINT; print the listening address first (a launcher waits for it)."""
    server = SimBusServer(host, port, channels)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    bound = await server.start()
    print(f"simbus: socketcand server on {host}:{bound} channels {','.join(channels)}", flush=True)
    await stop.wait()
    await server.stop()
    return server.stats


def port_number(text: str) -> int:
    """A TCP port for argparse: out of range it is a usage error, not the bind's OverflowError."""
    port = int(text)
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"{port} is not a TCP port (0-65535)")
    return port


def parser(parser_class: type[argparse.ArgumentParser] = argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The server's command line (`main` parses it): also read by the launch preflight, which passes
    a `parser_class` that raises where argparse would print and exit."""
    p = parser_class(
        prog="python -m runtime.drivers.can.simbus",
        description="Simulated CAN bus over TCP (socketcand protocol) for python-can's socketcand interface.",
    )
    p.add_argument("--host", default=DEFAULT_HOST, help="address to listen on (default: loopback only)")
    p.add_argument("--port", type=port_number, default=DEFAULT_PORT, help="TCP port; 0 picks a free one")
    p.add_argument(
        "--channel",
        action="append",
        dest="channels",
        help=f"bus name to host (repeatable; default {DEFAULT_CHANNEL})",
    )
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = parser().parse_args(argv)
    logging.basicConfig(
        level=args.log_level, stream=sys.stderr, format="%(asctime)s simbus %(levelname)s %(message)s"
    )
    stats = asyncio.run(serve(args.host, args.port, args.channels or [DEFAULT_CHANNEL]))
    log.info(
        "stopped: %d clients, %d frames in, %d out, %d dropped, %d invalid commands",
        stats.clients_connected,
        stats.frames_in,
        stats.frames_out,
        stats.frames_dropped,
        stats.invalid_commands,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
