"""The lifecycle contract every simulator shares (``simulators/base.py``), checked on all five protocols."""

from __future__ import annotations

import socket
import threading

import numpy as np
import pytest

from tests.helpers import free_port, wait_until
from visemespace.drivers.recordings import Recording
from visemespace.simulators import PROTOCOLS, simulator_class
from visemespace.simulators.base import Simulator
from visemespace.simulators.replay import ReplayOptions

FAST = ReplayOptions(realtime=False)


def _recording(n: int = 30) -> Recording:
    rng = np.random.default_rng(5)
    return Recording(("a", "b", "c"), rng.normal(size=(n, 3, 3)), 100.0, units="mm", name="take")


def _make(protocol: str, options: ReplayOptions) -> Simulator:
    kwargs: dict[str, object] = {}
    if protocol == "osc":  # a sender: somewhere nobody listens is fine for UDP
        kwargs["port"] = free_port(socket.SOCK_DGRAM)
    sim = simulator_class(protocol)(_recording(), options=options, **kwargs)
    assert isinstance(sim, Simulator)
    return sim


@pytest.fixture(params=sorted(PROTOCOLS))
def protocol(request: pytest.FixtureRequest) -> str:
    return str(request.param)


def test_finished_is_an_event_set_at_the_end_of_the_recording(protocol):
    sim = _make(protocol, FAST)
    assert isinstance(sim.finished, threading.Event) and not sim.finished.is_set()
    try:
        address = sim.start()
        assert sim.start() == address  # a second start while running: the same address
        assert sim.wait(10) and sim.finished.is_set() and sim.error is None
    finally:
        sim.stop()
    sim.stop()  # idempotent
    assert sim.finished.is_set()


def test_stop_is_not_the_end_of_the_recording(protocol):
    sim = _make(protocol, ReplayOptions(loop=True))
    with sim:
        assert not sim.wait(0.05)
    assert not sim.finished.is_set()
    with pytest.raises(RuntimeError, match="stopped"):
        sim.start()


def test_start_returns_the_port_or_the_device_and_where_names_it(protocol):
    sim = _make(protocol, ReplayOptions(loop=True))
    try:
        address = sim.start()
        if protocol == "serial":
            assert isinstance(address, str) and address.startswith("/dev/") and address in sim.where
        else:
            assert isinstance(address, int) and address > 0 and f":{address}" in sim.where
            assert sim.where.startswith(f"{protocol}://")
    finally:
        sim.stop()
    assert "\n" not in sim.where


def test_serve_forever_returns_after_stop_from_another_thread(protocol):
    sim = _make(protocol, ReplayOptions(loop=True))
    thread = threading.Thread(target=sim.serve_forever)
    thread.start()
    try:
        wait_until(lambda: sim.address is not None)  # started (a stop during start() would wait anyway)
    finally:
        sim.stop()
        thread.join(timeout=10)
    assert not thread.is_alive() and not sim.finished.is_set()


@pytest.mark.parametrize("protocol", ["osc", "serial"])
def test_a_sender_serve_forever_returns_at_the_end_of_the_recording(protocol):
    sim = _make(protocol, FAST)
    sim.serve_forever()  # returns by itself: a sender has nothing left to do
    assert sim.finished.is_set()


class _Failing(Simulator):
    protocol = "test"

    def __init__(self) -> None:
        super().__init__()
        self.released = 0

    @property
    def where(self) -> str:
        return "test://nowhere"

    def _open(self) -> int:
        return 1

    def _workers(self):
        return [(self._boom, "boom")]

    def _boom(self) -> None:
        raise OSError("the line went away")

    def _release(self) -> None:
        self.released += 1


def test_a_failing_loop_is_recorded_not_finished():
    sim = _Failing()
    sim.serve_forever()  # the only loop died: nothing left to serve
    assert isinstance(sim.error, OSError) and "went away" in str(sim.error)
    assert not sim.finished.is_set() and sim.released == 1
