"""The lifecycle every protocol simulator shares: start, worker threads, end of recording, stop.

A subclass says what to open and which loops to run; :class:`Simulator` runs them and gives every
simulator the same surface, which ``visemespace simulate`` (and tests) rely on:

- ``start() -> int | str``: open what the protocol needs (sockets, a pty) in the calling thread, so a port
  in use or a missing device raises there, then run the worker loops in daemon threads. Returns the bound
  port (network simulators; OSC: the destination port) or the device path (serial). Calling it again while
  running returns the same value; after ``stop()`` it raises ``RuntimeError`` (make a new simulator).
- ``finished``: a :class:`threading.Event`, set when the replay played the recording to its end by itself.
  It is never set with ``loop``, by ``stop()``, or when a worker failed. ``wait(timeout) -> bool`` waits
  for it. (QTM clears it when a client starts a new measurement.)
- ``error``: the exception that ended a worker loop early, else None (it is also logged).
- ``stop()``: end the loops, close everything, join the threads. Idempotent.
- ``serve_forever()``: ``start()`` if needed, block until ``stop()`` from another thread, Ctrl-C, or every
  worker loop returned (a sender such as OSC or serial has nothing left to do at the end of the recording;
  a server keeps accepting clients), then ``stop()``.
- ``where``: one line for the CLI saying where it serves; ``address``: what ``start()`` returned, None before.
- A context manager: ``with Sim(rec) as sim:`` starts and stops it.
"""

from __future__ import annotations

import logging
import socket
import threading
from collections.abc import Callable, Iterable
from typing import ClassVar, Self

log = logging.getLogger(__name__)

Worker = tuple[Callable[[], None], str]  # (loop, thread name suffix)


def open_socket(protocol: str, kind: int, host: str, port: int, backlog: int = 0) -> socket.socket:
    """A socket bound to ``(host, port)`` (port 0: the OS picks): UDP for ``socket.SOCK_DGRAM``, else a TCP
    listener (``SO_REUSEADDR``, ``backlog``). A failure closes it and raises ``OSError`` naming the simulator."""
    sock = socket.socket(socket.AF_INET, kind)
    try:
        if kind == socket.SOCK_STREAM:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((host, port))
        if kind == socket.SOCK_STREAM:
            sock.listen(backlog)
    except OSError as exc:
        sock.close()
        raise OSError(f"{protocol} simulator cannot bind {host}:{port}: {exc}") from None
    return sock


class Simulator:
    """Base class of the protocol simulators; see the module docstring for the contract.

    Thread safety: ``start()`` and ``serve_forever()`` belong to the thread that owns the simulator;
    ``stop()``, ``wait()``, ``finished``, ``error``, ``address`` and ``where`` may be used from any thread, including a
    worker thread (a thread never joins itself). A ``stop()`` that races a ``start()`` in another thread
    waits for it to finish, then stops what it started; a ``start()`` after that raises. Subclass loops
    must return soon after ``self._stop`` is set, or after ``_interrupt()`` closed what they block on.
    The subclasses' counters (``sent``, ``frames_sent`` ...) are plain ints updated by their worker
    threads; reading one from another thread gives a recent value.

    Subclasses implement ``_open()`` (returns what ``start()`` returns), ``_workers()`` and ``where``; they
    may override ``_interrupt()`` (wake threads blocked in I/O; return extra threads to join, such as
    per-client ones) and ``_release()`` (close what is left once the threads are joined). A replay loop
    calls ``_recording_ended()`` when its frame iterator ran out.
    """

    protocol: ClassVar[str] = ""

    def __init__(self) -> None:
        self._stop = threading.Event()
        #: set when the recording played to its end by itself (see the module docstring)
        self.finished = threading.Event()
        self.error: BaseException | None = None
        self._idle = threading.Event()  # set by stop() or when the last worker loop returned
        self._threads: list[threading.Thread] = []
        self._address: int | str | None = None
        self._live = 0  # worker loops still running
        self._live_lock = threading.Lock()
        self._lifecycle = threading.Lock()  # a stop() from another thread waits for a start() under way

    # -- for subclasses -----------------------------------------------------------------------------------
    def _open(self) -> int | str:
        raise NotImplementedError

    def _workers(self) -> list[Worker]:
        raise NotImplementedError

    def _interrupt(self) -> Iterable[threading.Thread]:
        return ()

    def _release(self) -> None:
        pass

    @property
    def where(self) -> str:
        """Where it serves, in one line (for the CLI)."""
        raise NotImplementedError

    @property
    def address(self) -> int | str | None:
        """What ``start()`` returned (the port or the device path); None until it has opened them."""
        return self._address

    def _recording_ended(self) -> None:
        """Called by a replay loop whose frames ran out: ``finished``, unless ``stop()`` cut it short."""
        if not self._stop.is_set():
            self.finished.set()

    # -- lifecycle ----------------------------------------------------------------------------------------
    def start(self) -> int | str:
        """Open and serve in background threads; the port (or device path). See the module docstring."""
        with self._lifecycle:
            if self._stop.is_set():
                raise RuntimeError(f"this {self.protocol} simulator was stopped; create a new one")
            if self._address is not None:
                return self._address
            address = self._open()
            self._address = address
            workers = self._workers()
            self._live = len(workers)
            for loop, name in workers:
                thread = threading.Thread(target=self._run, args=(loop,), name=f"{self.protocol}-sim-{name}",
                                          daemon=True)
                self._threads.append(thread)
                thread.start()
            return address

    def _run(self, loop: Callable[[], None]) -> None:
        try:
            loop()
        except Exception as exc:
            name = threading.current_thread().name
            if self._stop.is_set():  # during stop, errors from closed sockets are expected
                log.debug("%s simulator: %s ended while stopping: %s", self.protocol, name, exc)
            else:
                self.error = exc
                log.error("%s simulator: %s failed: %s", self.protocol, name, exc, exc_info=True)
        finally:
            with self._live_lock:
                self._live -= 1
                last = self._live == 0
            if last:
                self._idle.set()

    def wait(self, timeout: float | None = None) -> bool:
        """Wait until the recording played to its end; True if it did within ``timeout`` seconds."""
        return self.finished.wait(timeout)

    def stop(self) -> None:
        """Stop serving: end the loops, close every socket or device, join the threads."""
        with self._lifecycle:
            self._stop.set()
        extra = list(self._interrupt())
        current = threading.current_thread()
        for thread in self._threads + extra:
            if thread is not current:
                thread.join(timeout=5.0)
        self._release()
        self._idle.set()

    def serve_forever(self) -> None:
        """``start()`` if needed and block until ``stop()``, Ctrl-C or the end of every loop; then ``stop()``."""
        try:
            self.start()
            while not self._idle.wait(0.5):
                pass
        except KeyboardInterrupt:
            pass
        finally:
            self.stop()

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
