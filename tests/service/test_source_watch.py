"""The source-state counters of the capture thread (:class:`SourceWatch`), on a clock the test sets.

The end-to-end service tests cannot hold these: whether a stall is counted there depends on how long the
host takes between frames. Here each call gets its time explicitly.
"""

from __future__ import annotations

from types import SimpleNamespace

from visemespace.daemon.service.capture import STALL_AFTER, SourceWatch
from visemespace.daemon.service.status import ServiceCounters


def _watch(t0: float) -> tuple[SourceWatch, SimpleNamespace, ServiceCounters]:
    driver = SimpleNamespace(stats=SimpleNamespace(reconnects=0), url=SimpleNamespace(raw="test://watch"),
                             connected=True)
    counters = ServiceCounters()
    watch = SourceWatch(driver, counters)  # type: ignore[arg-type]  # (the attributes it reads)
    watch.last = t0
    return watch, driver, counters


def _frame(watch: SourceWatch, counters: ServiceCounters, now: float) -> None:
    watch.frame(now)  # what capture_loop does for a frame: the watch first, then the count
    counters.frames_in += 1


def test_waiting_for_the_first_frame_is_neither_a_stall_nor_an_interruption() -> None:
    watch, _, c = _watch(100.0)
    for k in range(1, 40):  # 39 empty reads over ~4 s before the source sends anything
        watch.idle(100.0 + 0.1 * k)
    assert c.stalls == 0 and c.source_idle > STALL_AFTER  # idle is reported, but nothing had come yet
    _frame(watch, c, 104.0)
    assert c.stalls == 0 and c.interruptions == 0 and c.source_idle == 0.0


def test_a_gap_after_frames_is_one_stall_and_the_frames_after_it_one_interruption() -> None:
    watch, _, c = _watch(0.0)
    for k in range(10):
        _frame(watch, c, k / 60)
    last = 9 / 60
    watch.idle(last + 0.9 * STALL_AFTER)
    assert c.stalls == 0  # not yet
    for t in (last + 1.1 * STALL_AFTER, last + 2 * STALL_AFTER, last + 3 * STALL_AFTER):
        watch.idle(t)
    assert c.stalls == 1  # one gap, one stall, however many empty reads
    assert c.source_idle == 3 * STALL_AFTER
    _frame(watch, c, last + 3.5 * STALL_AFTER)
    assert c.interruptions == 1 and c.last_gap_s == 3.5 * STALL_AFTER and c.source_idle == 0.0
    _frame(watch, c, last + 3.5 * STALL_AFTER + 1 / 60)
    assert c.stalls == 1 and c.interruptions == 1  # streaming again


def test_a_reconnect_is_an_interruption_even_without_a_stall() -> None:
    watch, driver, c = _watch(0.0)
    _frame(watch, c, 0.0)
    driver.stats.reconnects = 1  # the driver dropped and re-made its connection between two frames
    _frame(watch, c, 0.2)
    assert c.stalls == 0 and c.interruptions == 1 and c.last_gap_s == 0.2
