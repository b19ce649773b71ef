"""QTM RT decoding speed: frames/s the qtm:// driver turns into MarkerFrames, at 17 and 64 markers.

Three figures per marker count, each next to ``tcp_read_baseline`` of the same Data packet in the same run
(a bare loop that only reads the packet's bytes from loopback TCP):

- decode from bytes: PacketReader + the driver's packet handling on an in-memory stream (its session adopted
  on a socket pair that carries nothing);
- driver over TCP: a server thread does the handshake and then sends the packet back to back; the driver
  reads MarkerFrames with ``read()``;
- qtm-rt's own decoder (``QRTPacket(...).get_3d_markers()``) on the same bytes, for reference.
"""

from __future__ import annotations

import socket
import statistics
import threading
import time
from collections.abc import Callable

import numpy as np

from bench.common import row, tcp_read_baseline
from visemespace.drivers.qtm.codec import (
    GREETING,
    ComponentType,
    PacketReader,
    build_parameters_xml,
    encode_command,
    encode_frame,
    encode_xml,
    parse_parameters,
)
from visemespace.drivers.qtm.driver import QTMDriver
from visemespace.drivers.urls import SourceURL

COUNT = 20000


def _packet(n_markers: int) -> bytes:
    rng = np.random.default_rng(n_markers)
    pos = rng.normal(scale=200.0, size=(n_markers, 3))
    pos[::7] = np.nan
    return encode_frame(1000, 16.6, pos, [ComponentType.C3D])


def _labels(n: int) -> tuple[str, ...]:
    return tuple(f"M{i:02d}" for i in range(n))


def decode_from_bytes(packet: bytes, n_markers: int, count: int) -> float:
    driver = QTMDriver(SourceURL.parse("qtm://127.0.0.1:1"))
    ours, peer = socket.socketpair()  # where the driver's commands would go (none are sent here)
    driver.adopt_session(ours, parse_parameters(build_parameters_xml("1.25", frequency=100,
                                                                      labels=_labels(n_markers))))
    blob = packet * 500
    reader = PacketReader()
    done = 0
    t0 = time.perf_counter()
    try:
        while done < count:
            for ptype, payload in reader.data_received(blob):
                if driver.feed_packet(ptype, payload) is not None:
                    done += 1
        return done / (time.perf_counter() - t0)
    finally:
        driver.close()
        peer.close()


def qtm_rt_decode(packet: bytes, count: int) -> float:
    from qtm_rt.packet import QRTPacket

    payload = packet[8:]
    t0 = time.perf_counter()
    for _ in range(count):
        QRTPacket(payload).get_3d_markers()
    return count / (time.perf_counter() - t0)


def driver_over_tcp(packet: bytes, n_markers: int, count: int) -> float:
    listener = socket.create_server(("127.0.0.1", 0))
    port = listener.getsockname()[1]
    xml = encode_xml(build_parameters_xml("1.25", frequency=100, labels=_labels(n_markers)))

    def serve() -> None:
        conn, _ = listener.accept()
        with conn:
            conn.sendall(encode_command(GREETING))
            reader = PacketReader()
            seen = 0
            while seen < 3:  # Version, GetParameters, StreamFrames
                for _, payload in reader.data_received(conn.recv(4096)):
                    seen += 1
                    if payload.lower().startswith(b"version"):
                        conn.sendall(encode_command("Version set to 1.25"))
                    elif payload.lower().startswith(b"getparameters"):
                        conn.sendall(xml)
            blob = packet * 256
            sent = 0
            while sent < count:
                n = min(256, count - sent)
                conn.sendall(blob if n == 256 else packet * n)
                sent += n
            conn.recv(1)  # until the driver closes

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    driver = QTMDriver(SourceURL.parse(f"qtm://127.0.0.1:{port}"))
    driver.open()
    got = 0
    t0 = time.perf_counter()
    while got < count:
        if driver.read(5.0) is None:
            raise RuntimeError("benchmark server stalled")
        got += 1
    dt = time.perf_counter() - t0
    driver.close()
    thread.join(timeout=5)
    listener.close()
    return count / dt


def _median(measure: Callable[..., float], *args: object, repeats: int = 3) -> float:
    return statistics.median(measure(*args) for _ in range(repeats))


def main() -> None:
    print(f"QTM RT 3D frames, {COUNT} per figure (frames/s; baseline = bare TCP read of the same packet)")
    for n in (17, 64):
        packet = _packet(n)
        base = tcp_read_baseline(packet, COUNT)
        print(f" {n} markers, packet {len(packet)} bytes")
        figures = [
            ("decode from bytes (reader + driver)", _median(decode_from_bytes, packet, n, COUNT)),
            ("driver.read() over loopback TCP", _median(driver_over_tcp, packet, n, COUNT)),
            ("qtm-rt QRTPacket + get_3d_markers (reference)", _median(qtm_rt_decode, packet, COUNT)),
        ]
        for name, value in figures:
            row(name, value, "frames/s", base, "tcp read")


if __name__ == "__main__":
    main()
