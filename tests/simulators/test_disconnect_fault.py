"""The replay's disconnect fault, over loopback, for every network simulator whose driver reconnects by
itself (NatNet over UDP, QTM over TCP): the driver sees the connection drop and connects again, and no
packet is counted bad on the way. NatNet's simulator forgets its clients but still answers the echo probe,
so the driver sends NAT_CONNECT again on the same connection (``resubscribes``) rather than reconnecting.
(Vicon's, with ServerPush and frame-number checks, is in ``test_vicon_loopback.py``.)"""

from __future__ import annotations

import pytest

from tests.helpers import jaw_with_gaps, wait_until
from visemespace.drivers import open_source
from visemespace.drivers.base import Driver
from visemespace.drivers.natnet.driver import NatNetDriver
from visemespace.simulators import simulator_class
from visemespace.simulators.replay import Faults, ReplayOptions

pytestmark = pytest.mark.usefixtures("no_thread_leak")


def _connected_again(d: Driver) -> bool:
    if isinstance(d, NatNetDriver):
        return d.resubscribes >= 1 or d.stats.reconnects >= 1
    return d.stats.reconnects >= 1


@pytest.mark.parametrize("protocol, query", [("natnet", "?timeout=0.3"), ("qtm", "")])
def test_disconnect_fault_makes_the_driver_connect_again(animface, protocol: str, query: str) -> None:
    opts = ReplayOptions(speed=4, loop=True, faults=Faults(disconnect_every=0.5))
    with simulator_class(protocol)(jaw_with_gaps(animface), options=opts) as sim:
        d = open_source(f"{protocol}://127.0.0.1:{sim.port}{query}")
        try:
            wait_until(lambda: d.read(0.1) is not None and _connected_again(d), timeout=10)
            assert d.stats.bad_packets == 0
        finally:
            d.close()
