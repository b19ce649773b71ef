"""Vicon CGStream: frame decode throughput (bytes -> MarkerFrame) and the lossless ServerPush rate.

Decode: one steady-state frame packet (FrameInfo, Timecode, LabeledRecons, empty UnlabeledRecons,
LatencyInfo, Contents) fed to the driver's framing and packet path, at 17 and 64 markers, next to a bare
``recv_into`` loop reading the same packet over loopback TCP (``bench.common.tcp_read_baseline``).

Push: the simulator serves a paced synthetic stream at increasing rates for about a second each; a
driver in push mode reads it; the highest rate with no missing frame is reported.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterator

import numpy as np

from bench.common import per_call, row, tcp_read_baseline
from visemespace.drivers import open_source
from visemespace.drivers import vicon_codec as vc
from visemespace.drivers.recordings import Recording
from visemespace.drivers.urls import SourceURL
from visemespace.drivers.vicon import ViconDriver
from visemespace.simulators.vicon import ViconSimulator


def recording(n_markers: int, n_frames: int = 10, rate: float = 100.0) -> Recording:
    rng = np.random.default_rng(1)
    labels = tuple(f"M{i:02d}" for i in range(n_markers))
    return Recording(labels, rng.normal(0, 100, (n_frames, n_markers, 3)), rate, "mm", name="Bench")


def packets(n_markers: int) -> tuple[bytes, bytes]:
    """(first packet with statics, steady-state dynamic-only packet) as the simulator sends them."""
    sim = ViconSimulator(recording(n_markers))
    positions = sim.recording.positions[1]
    return sim.encode(1, positions, True), sim.encode(1, positions, False)


def decode_rate(n_markers: int) -> float:
    first, steady = packets(n_markers)
    driver = ViconDriver(SourceURL.parse("vicon://127.0.0.1:1"))
    driver._first = False
    reader = vc.PacketReader()
    for body in reader.data_received(first):
        driver._packet(body)

    def one() -> None:
        for body in reader.data_received(steady):
            if driver._packet(body) is None:
                raise RuntimeError("no frame decoded")

    return 1.0 / per_call(one)


def push_lossless(rate: float, seconds: float = 1.0) -> bool:
    rec = recording(17, 2, rate)
    positions = rec.positions[0]

    def source(stop: threading.Event) -> Iterator[tuple[int, float, np.ndarray]]:
        t0 = time.monotonic()
        for seq in range(int(rate * seconds)):
            stop.wait(max(0.0, t0 + seq / rate - time.monotonic()))
            if stop.is_set():
                return
            yield seq, seq / rate, positions

    sim = ViconSimulator(rec, source=source)
    sim.start()
    driver = open_source(f"vicon://127.0.0.1:{sim.port}?mode=push")
    try:
        seqs = []
        deadline = time.monotonic() + seconds + 3.0
        while time.monotonic() < deadline:
            frame = driver.read(0.3)
            if frame is None:
                if sim.finished.is_set():
                    break
                continue
            seqs.append(frame.seq)
        return (
            bool(seqs)
            and driver.stats.missing_frames == 0
            and sim.frames_skipped == 0
            and seqs[-1] == int(rate * seconds) - 1
        )
    finally:
        driver.close()
        sim.stop()


def main() -> None:
    print("decode (frame packet bytes -> MarkerFrame) vs bare loopback TCP read of the same packet")
    for n in (17, 64):
        _, steady = packets(n)
        rate = decode_rate(n)
        base = tcp_read_baseline(steady, 20_000)
        row(f"{n} markers ({len(steady)} B/packet) frames/s", rate, "f/s", base, "tcp read")
    print("ServerPush simulator -> driver on loopback, 1 s per rate (17 markers)")
    logging.getLogger("visemespace").setLevel(logging.ERROR)  # a benchmark entry point: no per-gap warnings
    best = 0.0
    for rate in (250.0, 500.0, 1000.0, 2000.0, 4000.0, 8000.0):
        ok = push_lossless(rate)
        row(f"push at {rate:.0f} Hz lossless", 1.0 if ok else 0.0, "(1 = yes)")
        if not ok:
            break
        best = rate
    row("highest lossless ServerPush rate tried", best, "Hz", 100.0, "typical capture rate")


if __name__ == "__main__":
    main()
