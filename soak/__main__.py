"""``python -m soak``: 10^6 frames from a simulated Vicon source through the daemon, at half the highest
lossless rate, with the daemon's memory and file handles watched.

1. Rate: half (``HEADROOM``) the highest speed at which a 2-s Vicon ServerPush run is lossless on this
   machine now (the benchmark's own probe, :func:`bench.bench_daemon.push_run`, from 3000 Hz up; 1500 and
   600 Hz when even 3000 Hz is not), unless ``--rate`` is given. The soak looks for leaks and losses over a
   long run, not for speed (``bench/``): a burst rate held for 10^6 frames on a shared machine measures the
   machine's other work.
2. The Vicon simulator replays the bundled jaw take (looped) in ServerPush at that rate; the daemon runs in a
   child process as ``visemespace run`` would (:class:`bench.bench_daemon.Child`); this process subscribes
   to its FAP stream and counts frame numbers.
3. Every ``--window`` frames it samples the child's RSS (``/proc/PID/status`` VmRSS) and open file
   descriptors (``/proc/PID/fd``), and notes the longest capture queue the daemon's ``status`` topic
   reported in that window (a backlog the daemon worked off; Python keeps the memory it took), and the time
   the daemon's threads spent runnable but waiting for a CPU (``/proc/PID/task/*/schedstat``, summed over
   threads): the share of a stall that was the machine's other work.

Reported: frames received and the gaps in their ``seq``, split into frames the simulator never sent (they
fell out of its ServerPush ring: the skips it recorded between the first and the last frame received) and
the rest, lost by the daemon or after it; the frames never sent split again by the daemon socket's send
queue at the skip (over ``READER_BEHIND`` bytes: the daemon had stopped reading, so they are the daemon's
loss; else the simulator's writer was behind); frames the daemon took in but did not publish (its ``frames_in`` -
``frames_out``); RSS at start, after the first window and at the end, the growth from the first to the last
window; file handles at start, at each window and at the end. The run stops by itself after ``--frames``
frames or at its deadline (twice the run's nominal time plus a minute), whichever is first.

Exit status 1 when the run did not complete, the daemon reported no frame counts, the daemon took in a
frame it did not publish, a gap is not one the simulator caused, the simulator skipped frames because the
daemon did not read them, a frame came out of order, RSS grew by
``--max-growth`` MiB or more, or the open files at both the last sample and the end are more than at the
first sample (a leak; one file open at one sample is not). Frames the simulator never sent while the
daemon was reading are reported, not counted against the daemon.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import msgpack
import zmq

from bench.bench_daemon import MODEL, TAKE, Child, free_port, push_run

SPEEDS = (50.0, 100.0, 133.0, 166.0, 200.0, 250.0, 333.0)  # x the take's 60 Hz, as the benchmark tries
HEADROOM = 0.5  # the soak's rate as a fraction of the highest rate a 2-s run is lossless at
READER_BEHIND = 64 << 10  # bytes queued to the daemon at a skip beyond which it had stopped reading
SLOWER = (25.0, 10.0)  # tried in turn when even the benchmark's slowest is not lossless (a busy machine)


def rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def runqueue_wait_s(pid: int) -> float:
    """Seconds the threads of ``pid`` have spent runnable but waiting for a CPU (``/proc/PID/task/*/schedstat``,
    second field): how much the machine's other work kept the daemon from running. NaN without schedstat."""
    total = 0
    try:
        for task in Path(f"/proc/{pid}/task").iterdir():
            total += int((task / "schedstat").read_text().split()[1])
    except (OSError, IndexError, ValueError):
        return float("nan")
    return total / 1e9


def open_files(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/fd"))


def probe_rate(rec) -> float:
    """The highest lossless ServerPush rate (Hz) among :data:`SPEEDS`, 2-s runs (0 when none is)."""
    def lossless(speed: float) -> bool:
        ok, delivered = push_run("daemon", speed, 2.0, MODEL, rec)
        print(f"  probe: offered {60 * speed:7.0f} Hz, delivered {delivered:7.0f}/s, "
              f"{'lossless' if ok else 'LOSS or behind'}", flush=True)  # fmt: skip
        return ok

    best = 0.0
    for speed in SPEEDS:
        if not lossless(speed):
            break
        best = 60.0 * speed
    if not best:
        best = next((60.0 * s for s in SLOWER if lossless(s)), 0.0)
    return best


def soak(rec, rate: float, frames: int, window: int) -> dict:
    from visemespace.simulators.replay import ReplayOptions
    from visemespace.simulators.vicon.server import ViconSimulator

    sim = ViconSimulator(rec, options=ReplayOptions(speed=rate / rec.rate, loop=True), subject="face")
    port = sim.start()
    endpoint = f"tcp://127.0.0.1:{free_port()}"
    nominal = frames / rate
    deadline_s = 2.0 * nominal + 60.0
    try:
        child = Child("daemon", f"vicon://127.0.0.1:{port}?subject=face&mode=push", endpoint, MODEL)
    except BaseException:
        sim.stop()
        raise
    pid = child.proc.pid
    start = {"rss_mib": rss_mib(pid), "open_files": open_files(pid), "runqueue_wait_s": runqueue_wait_s(pid)}
    ctx = zmq.Context()
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    sub.setsockopt(zmq.RCVHWM, 0)
    sub.setsockopt(zmq.RCVTIMEO, 1000)
    sub.setsockopt(zmq.SUBSCRIBE, b"fap")
    sub.setsockopt(zmq.SUBSCRIBE, b"status")  # the daemon's own counters, about once a second
    sub.connect(endpoint)
    samples: list[dict] = []
    received = lost = backwards = 0
    queue_max, status = 0, {}
    first = last = None
    t0 = time.monotonic()
    deadline = t0 + deadline_s
    try:
        while received < frames and time.monotonic() < deadline:
            try:
                topic, payload = sub.recv_multipart()
            except zmq.Again:
                continue
            if topic == b"status":
                status = msgpack.unpackb(payload, strict_map_key=False)
                queue_max = max(queue_max, int(status.get("queue_len", 0)))
                continue
            seq = msgpack.unpackb(payload, strict_map_key=False)["seq"]
            if last is not None:
                if seq > last + 1:
                    lost += seq - last - 1
                elif seq <= last:
                    backwards += 1
            if first is None:
                first = seq
            last = seq
            received += 1
            if received % window == 0:
                samples.append({"frames": received, "seconds": time.monotonic() - t0, "rss_mib": rss_mib(pid),
                                "open_files": open_files(pid), "queue_max": queue_max,
                                "runqueue_wait_s": runqueue_wait_s(pid)})  # fmt: skip
                queue_max = 0
        elapsed = time.monotonic() - t0
        end = {"rss_mib": rss_mib(pid), "open_files": open_files(pid), "runqueue_wait_s": runqueue_wait_s(pid)}
    finally:
        sub.close(0)
        ctx.term()
        counters = child.stop()
        sim.stop()
    # ServerPush frames the simulator never sent (they fell out of its ring), those between the first and the
    # last frame received: only they can explain a gap in what the subscriber saw. The simulator's total also
    # counts frames before the subscriber's first and after its last (the daemon stopping), which can explain
    # none; subtracting that total from the gaps would hide as many frames lost after the daemon.
    skips = [k for k in sim.skips if first is not None and last is not None and first < k[0] <= last]
    in_window = sum(n for _, n, _ in skips)
    # A skip while the daemon's socket held a send queue of more than READER_BEHIND bytes: its receive
    # buffer was full, the daemon had stopped reading; otherwise the simulator's writer was the one behind.
    daemon_slow = sum(n for _, n, q in skips if q > READER_BEHIND)
    skips_complete = len(sim.skips) < (sim.skips.maxlen or 0)
    have_counters = "frames_in" in counters and "frames_out" in counters
    in_daemon = counters.get("frames_in", 0) - counters.get("frames_out", 0)
    growth = samples[-1]["rss_mib"] - samples[0]["rss_mib"] if len(samples) >= 2 else float("nan")
    fd_first = samples[0]["open_files"] if samples else start["open_files"]
    fd_last = min(samples[-1]["open_files"], end["open_files"]) if samples else end["open_files"]
    return {"rate_hz": rate, "frames_asked": frames, "frames_received": received, "frames_lost": lost,
            "first_seq": first, "last_seq": last, "never_sent": in_window,
            "never_sent_simulator_behind": in_window - daemon_slow,
            "skipped_by_source_whole_run": sim.frames_skipped, "skips_complete": skips_complete,
            "never_sent_daemon_not_reading": daemon_slow,
            "largest_send_queue_at_a_skip": max((q for _, _, q in skips), default=0),
            "daemon_counters_complete": have_counters,
            "lost_in_daemon": in_daemon, "gaps_not_skips": lost - in_window,
            "open_files_growth": fd_last - fd_first,
            "frames_backwards": backwards, "seconds": elapsed, "delivered_per_s": received / elapsed,
            "deadline_s": deadline_s, "complete": received >= frames, "start": start, "end": end,
            "rss_growth_first_to_last_window_mib": growth, "window": window, "samples": samples,
            "daemon_counters": counters,
            "daemon_status": {k: status.get(k) for k in ("frames_in", "frames_out", "dropped", "errors")}}  # fmt: skip


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="python -m soak", description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=1_000_000)
    ap.add_argument("--window", type=int, default=100_000, help="frames between samples (default 100000)")
    ap.add_argument("--rate", type=float, default=0.0, help="Hz; default: probe the highest lossless rate")
    ap.add_argument("--max-growth", type=float, default=10.0, help="MiB of RSS growth that fails the run")
    ap.add_argument("--out", default="soak-out.json", help="where the figures go as JSON")
    a = ap.parse_args(argv)
    from visemespace.drivers.recordings import load_recording

    rec = load_recording(TAKE)
    rate = a.rate
    if not rate:
        best = probe_rate(rec)
        rate = HEADROOM * best
        print(f"  highest lossless rate {best:g} Hz over 2 s; the soak runs at {HEADROOM:g} x that", flush=True)
    if not rate:
        print(f"soak: no lossless rate found (even {60 * SLOWER[-1]:g} Hz lost frames)", file=sys.stderr)
        return 1
    print(f"soak: {a.frames} frames at {rate:g} Hz (nominal {a.frames / rate:.0f} s)", flush=True)
    r = soak(rec, rate, a.frames, a.window)
    Path(a.out).write_text(json.dumps(r, indent=1))
    for s in r["samples"]:
        print(f"  {s['frames']:>8} frames {s['seconds']:7.1f} s  RSS {s['rss_mib']:7.1f} MiB  "
              f"open files {s['open_files']}  longest capture queue {s['queue_max']}  "
              f"daemon waited for a CPU {s['runqueue_wait_s'] - r['start']['runqueue_wait_s']:.1f} s")  # fmt: skip
    print(f"  received {r['frames_received']} of {r['frames_asked']} in {r['seconds']:.1f} s "
          f"({r['delivered_per_s']:.0f}/s), gaps {r['frames_lost']} between seq {r['first_seq']} and "
          f"{r['last_seq']}: never sent by the simulator {r['never_sent']}, other gaps (lost by the daemon or after "
          f"it) {r['gaps_not_skips']}; out of order {r['frames_backwards']}")
    print(f"  daemon: received but not published {r['lost_in_daemon']} (frames_in - frames_out over its whole run); "
          f"simulator: {r['skipped_by_source_whole_run']} frames skipped over its whole run")
    print(f"  of the {r['never_sent']} never sent, {r['never_sent_daemon_not_reading']} while the daemon was not "
          f"reading its socket (over {READER_BEHIND >> 10} KiB queued to it; the largest queue at a skip "
          f"{r['largest_send_queue_at_a_skip'] >> 10} KiB), {r['never_sent_simulator_behind']} while the simulator's "
          "writer was behind")
    print(f"  RSS start {r['start']['rss_mib']:.1f} MiB, end {r['end']['rss_mib']:.1f} MiB, growth from the first "
          f"to the last {a.window} frames {r['rss_growth_first_to_last_window_mib']:+.2f} MiB")
    print(f"  open files start {r['start']['open_files']}, end {r['end']['open_files']}, growth from the first "
          f"sample to the last two {r['open_files_growth']:+d}; daemon counters {r['daemon_counters']}")
    reasons = [why for why, failed in (
        ("incomplete run", not r["complete"]),
        ("no frame counts from the daemon", not r["daemon_counters_complete"]),
        ("frames the daemon received and did not publish", r["lost_in_daemon"]),
        ("gaps the simulator did not cause", r["gaps_not_skips"]),
        ("frames the daemon did not read in time (its socket backed up)", r["never_sent_daemon_not_reading"]),
        ("more skips than the simulator remembers", not r["skips_complete"]),
        ("frames out of order", r["frames_backwards"]),
        (f"RSS growth not under {a.max_growth:g} MiB", not r["rss_growth_first_to_last_window_mib"] < a.max_growth),
        ("open files grew", r["open_files_growth"] > 0),
    ) if failed]  # fmt: skip
    bad = bool(reasons)
    if r["never_sent_simulator_behind"]:
        print(f"  note: the simulator did not sustain {rate:g} Hz ({r['never_sent_simulator_behind']} frames never "
              "sent while the daemon was reading): the "
              "machine was busier than during the probe; those frames never reached the daemon")
    print("soak: " + (f"FAILED: {'; '.join(reasons)}" if bad else "passed"))
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
