"""NatNet decoding speed: frames/s the natnet:// driver turns into MarkerFrames, at 17 and 64 markers.

For protocol 3.1 and 4.1 frames as the simulator sends them (one marker set, the same markers as labelled
markers, NaN gaps), each figure next to a baseline of the same run:

- ``parse_frame`` + ``markerset_xyz`` (the codec alone) and ``feed_datagram`` (header check, frame index,
  positions to mm, MarkerFrame), from bytes in memory, next to the PyPI ``natnet`` 0.3.0 client's
  ``DataFrame.read_from_buffer`` of the same bytes when it is installed;
- over loopback UDP (``bench.common.udp_rate``): ``recvfrom_into`` + ``feed_datagram`` next to a bare
  loop on the same datagrams (the transport ceiling); the sender is a separate process, so it does not share the GIL.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial

import numpy as np

from bench.common import per_call, row, udp_rate
from visemespace.drivers.natnet.driver import NatNetDriver
from visemespace.drivers.natnet.frames import (
    encode_frame,
    labeled_markers,
    markerset_xyz,
    parse_frame,
)
from visemespace.drivers.natnet.messages import ServerInfo, encode_modeldef
from visemespace.drivers.natnet.wire import (
    decode_message,
)
from visemespace.drivers.urls import SourceURL

MARKERS = (17, 64)
VERSIONS = ((3, 1), (4, 1))
COUNT = 40_000

def _datagram(n: int, version: tuple[int, int]) -> bytes:
    pos = np.random.default_rng(n).normal(scale=0.2, size=(n, 3))  # metres
    pos[::7] = np.nan
    return encode_frame(1000, [("face", pos)], version, labeled=labeled_markers(pos), timestamp=16.6)


def _driver(n: int, version: tuple[int, int], data_port: int) -> NatNetDriver:
    """A driver set up as after a handshake with a server on 127.0.0.1 sending frames from ``data_port``."""
    driver = NatNetDriver(SourceURL.parse("natnet://127.0.0.1:1"))
    info = ServerInfo("bench", (3, 1, 0, 0), (*version, 0, 0), 10_000_000, data_port, False, "0.0.0.0")
    labels = tuple(f"M{i:02d}" for i in range(n))
    driver.adopt_session(info, decode_message(encode_modeldef([("face", labels)], version))[1])
    return driver


def _codec(payload: bytes, version: tuple[int, int]) -> np.ndarray:
    frame = parse_frame(payload, version)
    return markerset_xyz(payload, *frame.markersets["face"])


def _natnet_reference(datagram: bytes, version: tuple[int, int]) -> float | None:
    try:
        from natnet.data_frame import DataFrame
        from natnet.packet_buffer import PacketBuffer
        from natnet.version import Version
    except ImportError:
        return None
    v = Version(*version)

    def decode() -> object:
        buffer = PacketBuffer(datagram)
        buffer.pointer = 4
        return DataFrame.read_from_buffer(buffer, v)

    return 1 / per_call(decode)


def _feed(
    n: int, version: tuple[int, int], drivers: list[NatNetDriver]
) -> Callable[[memoryview, tuple[str, int]], object]:
    """``udp_rate``'s handler: datagrams into a driver whose data port is the sender's (known at the first
    datagram handled: the sender is another process); the driver is appended to ``drivers`` to be closed."""

    def feed(data: memoryview, addr: tuple[str, int]) -> None:
        if not drivers:
            drivers.append(_driver(n, version, addr[1]))
        if drivers[0].feed_datagram(bytes(data), addr) is None:
            raise RuntimeError("the driver rejected a benchmark datagram")

    return feed


def main() -> None:
    print("NatNet FRAMEOFDATA, frames/s (k/s)")
    for version in VERSIONS:
        for n in MARKERS:
            datagram = _datagram(n, version)
            payload = decode_message(datagram)[1]
            driver = _driver(n, version, 1511)
            addr = ("127.0.0.1", 1511)
            if driver.feed_datagram(datagram, addr) is None:  # measure decoding, not rejecting
                raise RuntimeError("the driver rejected a benchmark datagram")
            print(f" protocol {version[0]}.{version[1]}, {n} markers, {len(datagram)} B/frame")
            codec = 1 / per_call(partial(_codec, payload, version))
            feed = 1 / per_call(partial(driver.feed_datagram, datagram, addr))
            ref = _natnet_reference(datagram, version)
            ref_k = None if ref is None else ref / 1e3
            row("parse_frame + markerset_xyz (codec)", codec / 1e3, "k/s", ref_k, "natnet 0.3.0 decode")
            row("driver.feed_datagram -> MarkerFrame (mm)", feed / 1e3, "k/s", ref_k, "natnet 0.3.0 decode")
            driver.close()
            if ref is None:
                print("  (natnet 0.3.0 not installed: no reference decoder)")
            bare = udp_rate(datagram, COUNT)
            drivers: list[NatNetDriver] = []
            e2e = udp_rate(datagram, COUNT, _feed(n, version, drivers))
            for d in drivers:
                d.close()
            row("UDP loopback recvfrom_into + feed_datagram", e2e / 1e3, "k/s", bare / 1e3, "bare recvfrom_into")


if __name__ == "__main__":
    main()
