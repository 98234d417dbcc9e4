"""A vehicle's own MAVLink endpoint on asyncio: udpout / udpin / tcpin, pymavlink semantics.

- udpout:HOST:PORT  send to HOST:PORT from an ephemeral port; answer whoever writes to it.
- udpin:HOST:PORT   listen; send to the last peer heard (pymavlink's mavudp input=True).
- tcpin:HOST:PORT   listen; any number of clients, each with its own stream parser.

Bytes are parsed here with pymavlink's MAVLink parser (robust_parsing, so bad bytes come back as
MAVLink_bad_data instead of exceptions). A UDP datagram is parsed on its own: a frame cannot span
datagrams on UDP, so a truncated or garbage frame never swallows the next client message.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl_stub.config import Endpoint

log = logging.getLogger("sitl_stub.link")

Handler = Callable[[list[mavlink.MAVLink_message]], None]
# bytes per UDP datagram when frames are sent together: under a 1500-byte Ethernet MTU with the
# IP and UDP headers (ArduPilot SITL's UDP ports write what a loop produced, about this size)
DATAGRAM_MAX = 1400
ParserFactory = Callable[[], mavlink.MAVLink]


def reset_parser(parser: mavlink.MAVLink) -> None:
    """Drop a partial frame (pymavlink keeps it in buf until more bytes arrive)."""
    parser.buf = bytearray()
    parser.buf_index = 0
    parser.expected_length = mavlink.HEADER_LEN_V1 + 2


def parse(parser: mavlink.MAVLink, data: bytes) -> list[mavlink.MAVLink_message]:
    """All messages and bad-data records in `data`; never raises."""
    try:
        return parser.parse_buffer(data) or []
    except Exception as exc:  # noqa: BLE001 - a fuzzed byte must not reach the event loop
        reset_parser(parser)
        return [mavlink.MAVLink_bad_data(bytearray(data[:32]), f"parser error: {exc}")]


def bind_host(host: str) -> str:
    """Stay on loopback when the peer is on loopback."""
    return "127.0.0.1" if host.startswith("127.") or host == "localhost" else "0.0.0.0"


class _Udp(asyncio.DatagramProtocol):
    def __init__(self, link: Link) -> None:
        self.link = link

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.link._datagram(data, addr)

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable while no client listens: normal for udpout
        self.link.send_errors += 1


class Link:
    def __init__(self, endpoint: Endpoint, handler: Handler, parser_factory: ParserFactory) -> None:
        self.endpoint = endpoint
        self.handler = handler
        self.parser_factory = parser_factory
        self._udp: asyncio.DatagramTransport | None = None
        self._udp_parser: mavlink.MAVLink | None = None
        self._peer: tuple[str, int] | None = None
        self._server: asyncio.base_events.Server | None = None
        self._clients: dict[asyncio.StreamWriter, mavlink.MAVLink] = {}
        self._tasks: set[asyncio.Task] = set()
        self.send_errors = 0
        self.bytes_sent = 0

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        ep = self.endpoint
        if ep.scheme == "udpout":
            self._peer = (ep.host, ep.port)
            self._udp, _ = await loop.create_datagram_endpoint(
                lambda: _Udp(self), local_addr=(bind_host(ep.host), 0)
            )
            self._udp_parser = self.parser_factory()
        elif ep.scheme == "udpin":
            self._udp, _ = await loop.create_datagram_endpoint(
                lambda: _Udp(self), local_addr=(ep.host, ep.port)
            )
            self._udp_parser = self.parser_factory()
        else:
            self._server = await asyncio.start_server(self._client, ep.host, ep.port)

    @property
    def local_address(self) -> tuple[str, int]:
        """Where the link listens / sends from (useful with port 0)."""
        if self._udp is not None:
            return self._udp.get_extra_info("sockname")[:2]
        assert self._server is not None
        return self._server.sockets[0].getsockname()[:2]

    def connected(self) -> bool:
        return self._peer is not None or bool(self._clients)

    def send(self, data: bytes) -> None:
        if self._udp is not None:
            if self._peer is not None:
                self._udp.sendto(data, self._peer)
                self.bytes_sent += len(data)
            return
        for writer in list(self._clients):
            if writer.is_closing():
                continue
            # a client that stops reading must not make the stub buffer without bound
            if writer.transport.get_write_buffer_size() > 1 << 20:
                self.send_errors += 1
                continue
            writer.write(data)
            self.bytes_sent += len(data)

    def send_batch(self, frames: list[bytes]) -> None:
        """Several frames in as few writes as fit DATAGRAM_MAX bytes each (UDP), or one (TCP)."""
        if self._udp is None:
            self.send(b"".join(frames))
            return
        chunk: list[bytes] = []
        size = 0
        for f in frames:
            if chunk and size + len(f) > DATAGRAM_MAX:
                self.send(b"".join(chunk))
                chunk, size = [], 0
            chunk.append(f)
            size += len(f)
        if chunk:
            self.send(b"".join(chunk))

    def _datagram(self, data: bytes, addr: tuple[str, int]) -> None:
        if self.endpoint.scheme == "udpin":
            self._peer = addr
        parser = self._udp_parser
        assert parser is not None
        msgs = parse(parser, data)
        reset_parser(parser)
        if msgs:
            self.handler(msgs)

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        parser = self.parser_factory()
        self._clients[writer] = parser
        task = asyncio.current_task()
        if task is not None:
            self._tasks.add(task)
        try:
            while True:
                data = await reader.read(4096)
                if not data:
                    break
                msgs = parse(parser, data)
                if msgs:
                    self.handler(msgs)
        except (ConnectionError, asyncio.CancelledError):
            pass
        finally:
            self._clients.pop(writer, None)
            writer.close()
            if task is not None:
                self._tasks.discard(task)

    async def close(self) -> None:
        if self._udp is not None:
            self._udp.close()
            self._udp = None
        if self._server is not None:
            self._server.close()
            for writer in list(self._clients):
                writer.close()
            for task in list(self._tasks):
                task.cancel()
            await asyncio.gather(*self._tasks, return_exceptions=True)
            await self._server.wait_closed()
            self._server = None
