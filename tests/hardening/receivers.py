"""Garbage at every receiver port (the garbage study's second half): the ports, the bad input
made for each, and a relay that puts garbage into an Axis TCP stream between real frames.

Every port is a real ``livemocap ingest`` process fed by a real ``livemocap fake-capture``:

* ``mvn``, ``rokoko``, ``vmc``, ``axis-udp``: UDP datagrams to the receiver's port;
* ``natnet-data``: NatNet over multicast (239.255.42.99 on loopback), garbage sent to the data
  port's group; ``natnet-command``: the same stream, garbage sent to the receiver's command
  socket (where the server's replies arrive; its port is found in /proc);
* ``axis-tcp-text``, ``axis-tcp-binary``: the receiver connects to :class:`AxisRelay`, which
  connects to the emitter, forwards every real frame on the receiver's connection and puts
  garbage records between them (the emitter streams on its own connection, untouched).

Each bad datagram (or TCP garbage record) is built so that exactly one drop is its due: random
bytes that by chance pass the receiver's first framing check (a NatNet header whose length is
right, an Axis datagram starting like a frame) are drawn again.
"""

from __future__ import annotations

import socket
import struct
import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np

__all__ = ["PORTS", "AxisRelay", "datagrams", "tcp_records"]

#: Every receiver port the study injects at.
PORTS = (
    "mvn",
    "rokoko",
    "vmc",
    "natnet-data",
    "natnet-command",
    "axis-udp",
    "axis-tcp-text",
    "axis-tcp-binary",
)

DATAGRAM_KINDS = ("random", "truncated", "oversized", "empty")
TEXT_KINDS = ("random", "truncated", "non-ascii", "nan")
BINARY_KINDS = ("random", "bad-count", "nan", "version")

_AXIS_TOKEN = b"\xff\xdd"
_NATNET_FRAME = 7


def _heads(port: str) -> bytes:
    """A real-looking start of the port's datagrams (cut short, it is a truncated one)."""
    if port.startswith("natnet"):
        return struct.pack("<HH", _NATNET_FRAME, 400) + bytes(12)
    if port.startswith("axis"):
        return _AXIS_TOKEN + bytes([0, 0, 0, 1]) + struct.pack("<H", 60) + bytes(40)
    return {"mvn": b"MXTP02", "rokoko": b'{"version": 3, "scene"', "vmc": b"#bundle\x00"}[port]


def _plausible(port: str, data: bytes) -> bool:
    """Whether random bytes could pass the port's first framing check by chance."""
    if port.startswith("natnet"):
        return len(data) >= 4 and struct.unpack_from("<H", data, 2)[0] == len(data) - 4
    if port.startswith("axis"):
        return data[:1].isdigit() or data[:2] == _AXIS_TOKEN or data[:1] == b"\xff"
    return False


def datagrams(port: str, n: int, rng: np.random.Generator) -> Iterator[tuple[str, bytes]]:
    """``n`` (kind, bad datagram) pairs for a UDP port, round-robin over the kinds."""
    head = _heads(port)
    for k in range(n):
        kind = DATAGRAM_KINDS[k % len(DATAGRAM_KINDS)]
        if kind == "random":
            data = rng.bytes(int(rng.integers(1, 1400)))
            while _plausible(port, data):
                data = rng.bytes(len(data))
        elif kind == "truncated":
            data = head[: int(rng.integers(1, len(head) + 1))]
        elif kind == "oversized":
            data = rng.bytes(65000)
            while _plausible(port, data):
                data = rng.bytes(65000)
        else:
            data = b""
        yield kind, data


def tcp_records(binary: bool, real: bytes, rng: np.random.Generator, kind: str) -> bytes:
    """One garbage record of ``kind`` for an Axis TCP stream, made from the real frame ``real``.

    Each is dropped exactly once by the receiver, and leaves the stream in step for the real
    frame after it: text records end with "||"; a binary record is a whole frame with a bad
    header or values, or (``random``) bytes without the frame token, which the receiver skips to
    the next token (so a random record is always sent right before a frame).
    """
    if not binary:
        if kind == "random":
            letters = np.frombuffer(b"abcdefghijklmnopqrstuvwxyz .,:-_", np.uint8)
            body = bytes(rng.choice(letters, int(rng.integers(1, 400))))
            return b"x" + body + b" ||"  # starts with a letter: never empty, never a number
        if kind == "non-ascii":
            return bytes(rng.integers(0x80, 0x100, int(rng.integers(1, 400)), np.uint8)) + b"||"
        tokens = real.split(b"||")[0].split()
        if kind == "truncated":
            return b" ".join(tokens[: int(rng.integers(1, len(tokens) - 1))]) + b" ||"
        tokens[2 + int(rng.integers(0, len(tokens) - 2))] = b"nan"
        return b" ".join(tokens) + b" ||"
    if kind == "random":
        data = rng.bytes(int(rng.integers(1, 400)))
        while _AXIS_TOKEN in data or data.endswith(b"\xff"):
            data = rng.bytes(len(data))
        return data
    frame = bytearray(real)
    (count,) = struct.unpack_from("<H", frame, 6)
    if kind == "bad-count":
        extra = 1 + int(rng.integers(0, 20))
        struct.pack_into("<H", frame, 6, count + extra)
        return bytes(frame) + bytes(4 * extra)
    if kind == "nan":
        struct.pack_into("<f", frame, 64 + 4 * int(rng.integers(0, count)), float("nan"))
        return bytes(frame)
    frame[5] = 2  # major version 2
    return bytes(frame)


class AxisRelay(threading.Thread):
    """A TCP hop between an Axis emitter and a receiver that adds garbage between real frames.

    The receiver connects to :attr:`port`; the relay then connects to the emitter on
    ``upstream``, splits its stream into frames (text: up to "||"; binary: header + DataCount
    floats) and writes each frame in one ``sendall``, with ``per_frame`` garbage records before
    it once :meth:`start_garbage` was called, until ``count`` were sent.

    Attributes:
        frames: real frames forwarded.
        garbage: garbage records sent, by kind.
    """

    def __init__(
        self, upstream: int, *, binary: bool, count: int, per_frame: int, seed: int
    ) -> None:
        super().__init__(daemon=True, name="axis-relay")
        self.upstream = upstream
        self.binary = binary
        self.count = count
        self.per_frame = per_frame
        self.rng = np.random.default_rng(seed)
        self.frames = 0
        self.garbage: dict[str, int] = {}
        self.error: str | None = None
        self._go = threading.Event()
        self._stop = threading.Event()
        self.server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.server.bind(("127.0.0.1", 0))
        self.server.listen(1)
        self.port: int = self.server.getsockname()[1]

    @property
    def garbage_sent(self) -> int:
        return sum(self.garbage.values())

    def start_garbage(self) -> None:
        self._go.set()

    def stop(self) -> None:
        self._stop.set()

    def run(self) -> None:
        try:
            self._run()
        except OSError as exc:
            self.error = f"{type(exc).__name__}: {exc}"
        finally:
            self.server.close()

    def _run(self) -> None:
        self.server.settimeout(30)
        client, _ = self.server.accept()
        deadline = time.monotonic() + 30
        while True:  # the emitter may still be starting (an interpreter on a loaded machine)
            try:
                up = socket.create_connection(("127.0.0.1", self.upstream), timeout=10)
                break
            except ConnectionRefusedError:
                if time.monotonic() > deadline or self._stop.is_set():
                    raise
                time.sleep(0.1)
        up.settimeout(0.2)
        buf = bytearray()
        kinds = BINARY_KINDS if self.binary else TEXT_KINDS
        k = 0
        with client, up:
            while not self._stop.is_set():
                try:
                    data = up.recv(1 << 16)
                except TimeoutError:
                    continue
                if not data:
                    return
                buf += data
                for frame in self._frames(buf):
                    out = bytearray()
                    if self._go.is_set():
                        for _ in range(min(self.per_frame, self.count - self.garbage_sent)):
                            kind = kinds[k % len(kinds)]
                            k += 1
                            out += tcp_records(self.binary, frame, self.rng, kind)
                            self.garbage[kind] = self.garbage.get(kind, 0) + 1
                    client.sendall(bytes(out) + frame)
                    self.frames += 1

    def _frames(self, buf: bytearray) -> list[bytes]:
        out: list[bytes] = []
        if not self.binary:
            while (end := buf.find(b"||")) >= 0:
                out.append(bytes(buf[: end + 2]))
                del buf[: end + 2]
            return out
        while len(buf) >= 64:
            (count,) = struct.unpack_from("<H", buf, 6)
            need = 64 + 4 * count
            if len(buf) < need:
                break
            out.append(bytes(buf[:need]))
            del buf[:need]
        return out


def relay_summary(relay: AxisRelay) -> dict[str, Any]:
    return {"frames": relay.frames, "garbage": dict(relay.garbage), "error": relay.error}
