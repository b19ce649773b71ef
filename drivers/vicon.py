"""Vicon DataStream driver (``vicon://``): the CGStream TCP protocol the Vicon SDK client speaks.

URL format::

    vicon://HOST[:PORT][?subject=NAME][&mode=push|pull|prefetch]

- ``HOST``: IPv4 address or name of the machine running Nexus/Shogun/Tracker (or the simulator).
- ``PORT``: default 801.
- ``subject``: take the markers of this subject only, labelled by their marker names. Without it, a
  stream with one subject gives that subject's marker names; a stream with several subjects gives every
  marker of every subject, labelled ``"Subject:Marker"`` in SubjectInfo order. If the named subject is
  absent, frames are dropped (``stats.dropped``) with a warning naming the subjects that exist.
- ``mode``: ``push`` (default, ServerPush: RequestFrame{1} once, the server sends every frame),
  ``pull`` (ClientPull: RequestFrame{0} per read, answered with the server's latest frame, so repeats and
  skips are normal), ``prefetch`` (ClientPullPreFetch: RequestNextFrame{1} after each frame).

Positions are millimetres (f64 on the wire); an occluded marker (no LabeledRecon this frame) is NaN with
``valid`` False. ``seq`` is the server's FrameID, ``t_source`` = FrameID / rate, ``driver.rate`` =
135e6 / StreamInfo.FramePeriod. Extra per-frame state: ``unlabelled`` ((m, 3) mm), ``timecode``,
``latency`` (sum of LatencyInfo seconds, the SDK's GetLatencyTotal), ``network_latency`` (half the mean
Ping round trip), ``subjects``, ``axis_up``. Static/dynamic object caching follows the SDK client exactly
(see :class:`ViconStream` and ``docs/protocol-vicon.md``).
"""

from __future__ import annotations

import contextlib
import logging
import socket
import struct
import time
from collections import deque

import numpy as np

from . import vicon_codec as vc
from .base import Capabilities, Driver, DriverStats
from .frame import MarkerFrame
from .urls import SourceURL, SourceURLError

log = logging.getLogger(__name__)

MODES = ("push", "pull", "prefetch")
#: what the driver asks for (the SDK defaults plus LabeledRecons and UnlabeledRecons)
WANTED = frozenset({1, 2, 5, 6, 7, 23, 26, 29, 37, 39, 40, 100004})
CONNECT_TIMEOUT = 2.0
REQUEST_RETRY = 1.0  # the SDK gives up on a pull after 1000 ms; we ask again
PING_INTERVAL = 0.25
RECV_SIZE = 1 << 18
LINGER_0 = struct.pack("ii", 1, 0)  # close with RST, no lingering
DENSE_CELLS = 1 << 20  # largest (subject id x marker id) lookup table kept dense


def _mode(text: str) -> str:
    if text not in MODES:
        raise ValueError(f"{text!r} is not one of {', '.join(MODES)}")
    return text


class _Throttle:
    """At most one log line per ``interval`` seconds; counts what it suppressed."""

    def __init__(self, interval: float = 1.0) -> None:
        self.interval = interval
        self.next = 0.0
        self.suppressed = 0

    def warning(self, msg: str, *args: object) -> None:
        now = time.monotonic()
        if now < self.next:
            self.suppressed += 1
            return
        if self.suppressed:
            msg += " (%d similar message(s) suppressed)"
            args = (*args, self.suppressed)
        log.warning(msg, *args)
        self.suppressed = 0
        self.next = now + self.interval


class ViconStream:
    """Client-side state of one CGStream connection: packet bodies in, frames out. No sockets.

    Caching, as the SDK client does it: a packet holding any static object replaces the whole static
    set with that packet's statics, then copies from the previous set every type named in
    ``Contents.EnumsUnchanged`` (the previous value wins; a type the previous set lacked becomes empty).
    A packet with no static object keeps the previous set. Dynamic objects follow the same rule, and a
    packet holding any dynamic object is a frame, paired with the latest static set.
    """

    def __init__(self, subject: str | None, stats: DriverStats, name: str = "vicon") -> None:
        self.subject = subject
        self.stats = stats
        self.name = name
        self.static: dict[int, list] | None = None
        self.dynamic: dict[int, list] | None = None
        self.server_enums: frozenset[int] | None = None
        self.pings: list[int] = []
        self.labels: tuple[str, ...] = ()
        self.subjects: tuple[str, ...] = ()
        self.frame_period = 0
        self.axis_up = "z"
        self.unlabelled = np.zeros((0, 3))
        self.timecode: vc.Timecode | None = None
        self.latency_samples: tuple[tuple[str, float], ...] = ()
        self._subject_key: tuple[bytes, ...] | None = None
        self._dense: np.ndarray | None = None
        self._keys = np.zeros(0, np.uint64)
        self._cols = np.zeros(0, np.intp)
        self._missing = _Throttle(5.0)

    @property
    def rate(self) -> float:
        return vc.rate_of(self.frame_period)

    def reset(self) -> None:
        """Forget the cached objects (a new connection starts from nothing, as the SDK does)."""
        self.static = self.dynamic = None
        self.server_enums = None
        self.pings.clear()

    # -- one packet --------------------------------------------------------------------------------------
    def handle(self, body: bytes, t_recv: float) -> MarkerFrame | None:
        """Apply one packet body; return its frame if it is one. ``CodecError``: nothing was applied."""
        statics: dict[int, list] = {}
        dynamics: dict[int, list] = {}
        contents: vc.Contents | None = None
        enums = None
        pings = []
        for enum, payload in vc.split_objects(body):
            if enum in vc.STATIC_ENUMS:
                statics.setdefault(enum, []).append(_decode(enum, payload))
            elif enum in vc.DYNAMIC_ENUMS:
                dynamics.setdefault(enum, []).append(_decode(enum, payload))
            elif enum == vc.CONTENTS:
                contents = vc.decode_contents(payload)
            elif enum == vc.OBJECT_ENUMS:
                enums = vc.decode_object_enums(payload)
            elif enum == vc.PING:
                pings.append(vc.decode_ping(payload))
        if dynamics:  # validate before anything is applied
            frame_infos = dynamics.get(vc.FRAME_INFO)
            if not frame_infos and not (contents and self.dynamic and vc.FRAME_INFO in contents.unchanged):
                raise vc.CodecError("frame packet without FrameInfo")
        if enums is not None:
            self.server_enums = enums
        self.pings += pings
        unchanged = contents.unchanged if contents is not None else frozenset()
        if statics:
            if contents is not None and self.static is not None:
                _copy_unchanged(unchanged & vc.STATIC_ENUMS, self.static, statics)
            self.static = statics
            self._statics_changed()
        if not dynamics:
            return None
        if contents is not None and self.dynamic is not None:
            _copy_unchanged(unchanged & vc.DYNAMIC_ENUMS, self.dynamic, dynamics)
        self.dynamic = dynamics
        return self._frame(dynamics, t_recv)

    def _statics_changed(self) -> None:
        static = self.static or {}
        periods = static.get(vc.STREAM_INFO)
        self.frame_period = periods[-1] if periods else 0
        axis = static.get(vc.APPLICATION_INFO)
        self.axis_up = "y" if axis and axis[-1] == 1 else "z"
        infos: list[tuple[bytes, vc.SubjectInfo]] = static.get(vc.SUBJECT_INFO, [])
        key = tuple(raw for raw, _ in infos)
        if key != self._subject_key:
            self._subject_key = key
            self._build_map([info for _, info in infos])

    def _build_map(self, infos: list[vc.SubjectInfo]) -> None:
        """Labels and the (SubjectID, MarkerID) -> column lookup, once per SubjectInfo change."""
        self.subjects = tuple(s.name for s in infos)
        if self.subject is not None:
            chosen = [s for s in infos if s.name == self.subject][:1]
            qualify = False
        else:
            chosen = infos
            qualify = len(infos) > 1
        labels: list[str] = []
        sids: list[int] = []
        mids: list[int] = []
        seen: set[str] = set()
        for s in chosen:
            for marker_id, marker in s.markers:
                label = f"{s.name}:{marker}" if qualify else marker
                if label in seen:
                    log.warning("%s: duplicate marker %r in subject %r ignored", self.name, marker, s.name)
                    continue
                seen.add(label)
                labels.append(label)
                sids.append(s.subject_id)
                mids.append(marker_id)
        self.labels = tuple(labels)
        log.info("%s: subjects %s, %d marker(s)", self.name, ", ".join(self.subjects) or "none", len(labels))
        sid = np.array(sids, np.uint64)
        mid = np.array(mids, np.uint64)
        cols = np.arange(len(labels), dtype=np.intp)
        self._dense = None
        if len(labels) and (int(sid.max()) + 1) * (int(mid.max()) + 1) <= DENSE_CELLS:
            dense = np.full((int(sid.max()) + 1, int(mid.max()) + 1), -1, np.intp)
            dense[sid[::-1].astype(np.intp), mid[::-1].astype(np.intp)] = cols[::-1]  # first wins
            self._dense = dense
        keys = (sid << np.uint64(32)) | mid
        order = np.argsort(keys, kind="stable")
        self._keys, self._cols = keys[order], cols[order]

    def _columns(self, recs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(columns, positions (k, 3)) of the records that belong to a label."""
        s, m = recs["subject"], recs["marker"]
        if not len(self._keys):
            return np.zeros(0, np.intp), np.zeros((0, 3))
        if self._dense is not None:
            ns, nm = self._dense.shape
            inside = (s < ns) & (m < nm)
            col = np.full(len(recs), -1, np.intp)
            col[inside] = self._dense[s[inside], m[inside]]
        else:
            keys = (s.astype(np.uint64) << np.uint64(32)) | m.astype(np.uint64)
            at = np.minimum(np.searchsorted(self._keys, keys), len(self._keys) - 1)
            col = np.where(self._keys[at] == keys, self._cols[at], -1)
        hit = col >= 0
        return col[hit], recs["pos"][hit]

    def _frame(self, dyn: dict[int, list], t_recv: float) -> MarkerFrame | None:
        frame_id = dyn[vc.FRAME_INFO][-1] if dyn.get(vc.FRAME_INFO) else vc.NO_FRAME
        tcs = dyn.get(vc.TIMECODE)
        self.timecode = tcs[-1] if tcs else None
        lat = dyn.get(vc.LATENCY_INFO)
        self.latency_samples = lat[-1] if lat else ()
        unl = dyn.get(vc.UNLABELED_RECONS)
        self.unlabelled = unl[-1]["pos"].copy() if unl else np.zeros((0, 3))
        if frame_id == vc.NO_FRAME:
            self.stats.dropped += 1
            return None
        if self.subject is not None and self.subject not in self.subjects:
            self.stats.dropped += 1
            self._missing.warning("%s: no subject %r in the stream (subjects: %s)", self.name, self.subject,
                                  ", ".join(self.subjects) or "none")  # fmt: skip
            return None
        n = len(self.labels)
        positions = np.full((n, 3), np.nan)
        valid = np.zeros(n, bool)
        recs = dyn.get(vc.LABELED_RECONS)
        if recs and n:
            col, pos = self._columns(recs[-1])
            positions[col] = pos
            valid[col] = np.isfinite(pos).all(axis=1)  # a NaN from the wire is a gap too
        rate = self.rate
        return MarkerFrame(frame_id, frame_id / rate if rate else None, t_recv, self.labels, positions, valid)


def _copy_unchanged(types: frozenset[int], old: dict[int, list], new: dict[int, list]) -> None:
    for e in types:
        if e in old:
            new[e] = old[e]
        else:
            new.pop(e, None)


def _subject_info(payload: memoryview) -> tuple[bytes, vc.SubjectInfo]:
    raw = bytes(payload)
    return raw, vc.decode_subject_info(raw)


#: decoders of the objects the driver uses; the others are kept as raw bytes (their layout is not needed)
_DECODERS = {
    vc.SUBJECT_INFO: _subject_info,
    vc.FRAME_INFO: vc.decode_u32,
    vc.HARDWARE_FRAME_INFO: vc.decode_u32,
    vc.LABELED_RECONS: vc.decode_labeled_recons,
    vc.UNLABELED_RECONS: vc.decode_unlabeled_recons,
    vc.STREAM_INFO: vc.decode_stream_info,
    vc.APPLICATION_INFO: vc.decode_application_info,
    vc.TIMECODE: vc.decode_timecode,
    vc.LATENCY_INFO: vc.decode_latency_info,
    vc.FRAME_RATE_INFO: vc.decode_frame_rate_info,
    vc.OBJECT_QUALITY: vc.decode_object_quality,
    vc.SUBJECT_HEALTH: vc.decode_subject_health,
}


def _decode(enum: int, payload: memoryview) -> object:
    decoder = _DECODERS.get(enum)
    return decoder(payload) if decoder is not None else bytes(payload)


class ViconDriver(Driver):
    """A Vicon DataStream client; see the module docstring for the URL and the frame contents."""

    scheme = "vicon"
    capabilities = Capabilities(timestamps=True, unlabelled=True, subjects=True)

    def __init__(self, url: SourceURL) -> None:
        super().__init__(url)
        opts = url.options({"subject": (str, None), "mode": (_mode, "push")})
        if not url.host:
            raise SourceURLError(f"{url.raw!r}: no host (expected vicon://HOST[:PORT])")
        if url.path not in ("", "/"):
            raise SourceURLError(f"{url.raw!r}: vicon:// takes no path, got {url.path!r}")
        if opts["subject"] == "":
            raise SourceURLError(f"{url.raw!r}: subject= needs a name")
        self.host = url.host
        self.port = url.port or vc.DEFAULT_PORT
        self.mode: str = opts["mode"]
        self.subject: str | None = opts["subject"]
        self.stream = ViconStream(self.subject, self.stats, url.raw)
        self.network_latency: float | None = None
        self._sock: socket.socket | None = None
        self._reader = vc.PacketReader()
        self._rx = bytearray(RECV_SIZE)
        self._bad = _Throttle()
        self._first = True
        self._handshaken = False
        self._asked = 0.0  # monotonic time of the outstanding pull/prefetch request, 0 = none
        self._ping_id = 0
        self._last_ping = 0.0
        self._pending_pings: dict[int, float] = {}
        self._rtts: deque[float] = deque(maxlen=20)

    # -- state the daemon may read -----------------------------------------------------------------------
    @property
    def unlabelled(self) -> np.ndarray:
        """(m, 3) mm, the unlabelled markers of the last frame, in UnlabeledRecons order."""
        return self.stream.unlabelled

    @property
    def timecode(self) -> vc.Timecode | None:
        return self.stream.timecode

    @property
    def latency(self) -> float:
        """Sum of the last frame's LatencyInfo samples, seconds (the SDK's GetLatencyTotal)."""
        return float(sum(s for _, s in self.stream.latency_samples))

    @property
    def subjects(self) -> tuple[str, ...]:
        return self.stream.subjects

    @property
    def axis_up(self) -> str:
        return self.stream.axis_up

    # -- Driver hooks ------------------------------------------------------------------------------------
    def _connect(self) -> None:
        addr = socket.getaddrinfo(self.host, self.port, socket.AF_INET, socket.SOCK_STREAM)[0][4]
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
            sock.settimeout(CONNECT_TIMEOUT)
            sock.connect(addr)
        except OSError:
            sock.close()
            raise
        self._sock = sock
        self._reader.reset()
        self.stream.reset()
        self._first = True
        self._handshaken = False
        self._asked = 0.0
        self._pending_pings.clear()

    def _disconnect(self) -> None:
        sock, self._sock = self._sock, None
        if sock is None:
            return
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, LINGER_0)
            sock.shutdown(socket.SHUT_RDWR)
        sock.close()

    def _receive(self, deadline: float) -> MarkerFrame | None:
        sock = self._sock
        if sock is None:
            raise ConnectionError("not connected")
        view = memoryview(self._rx)
        while True:
            try:
                for body in self._reader.iter_packets():
                    frame = self._packet(body)
                    if frame is not None:
                        return frame
            except vc.FramingError as exc:
                self.stats.bad_packets += 1
                raise ConnectionError(f"CGStream framing lost: {exc}") from None
            self._ask(time.monotonic())
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            sock.settimeout(remaining)
            try:
                n = sock.recv_into(view)
            except TimeoutError:
                return None
            if not n:
                raise ConnectionError("the server closed the connection")
            self._reader.feed(view[:n])

    # -- protocol ----------------------------------------------------------------------------------------
    def _packet(self, body: bytes) -> MarkerFrame | None:
        try:
            frame = self.stream.handle(body, time.time())
        except vc.CodecError as exc:
            if self._first:
                raise ConnectionError(f"first packet unreadable ({exc})") from None
            self.stats.bad_packets += 1
            self._bad.warning("%s: bad packet dropped (%s)", self.url.raw, exc)
            return None
        if self._first:
            self._first = False
            if self.stream.server_enums is None:
                raise ConnectionError("the server did not send ObjectEnums first")
        out: list[tuple[int, bytes]] = []
        if not self._handshaken and self.stream.server_enums is not None:
            self._handshaken = True
            out.append((vc.OBJECT_ENUMS, vc.encode_object_enums(self.stream.server_enums & WANTED)))
            if self.mode == "push":
                out.append((vc.REQUEST_FRAME, vc.encode_request_frame(True)))
        now = time.monotonic()
        self._pings_back(now)
        if frame is not None:
            self._asked = 0.0
            self.labels = frame.labels
            self.rate = self.stream.rate or None
            if now - self._last_ping >= PING_INTERVAL:
                self._last_ping = now
                self._ping_id = (self._ping_id + 1) & 0xFFFFFFFFFFFFFFFF
                self._pending_pings[self._ping_id] = now
                if len(self._pending_pings) > 32:
                    self._pending_pings.pop(next(iter(self._pending_pings)))
                out.append((vc.PING, vc.encode_ping(self._ping_id)))
        self._ask(now, out)
        return frame

    def _ask(self, now: float, out: list[tuple[int, bytes]] | None = None) -> None:
        """Send the pull/prefetch request when none is outstanding (or it is stale), plus ``out``."""
        out = out if out is not None else []
        stale = not self._asked or now - self._asked > REQUEST_RETRY
        if self._handshaken and self.mode != "push" and stale:
            self._asked = now
            if self.mode == "pull":
                out.append((vc.REQUEST_FRAME, vc.encode_request_frame(False)))
            else:
                out.append((vc.REQUEST_NEXT_FRAME, vc.encode_u32(1)))
        if out and self._sock is not None:
            self._sock.settimeout(CONNECT_TIMEOUT)
            self._sock.sendall(vc.encode_packet(out))

    def _pings_back(self, now: float) -> None:
        pings = self.stream.pings
        for ping_id in pings:
            sent = self._pending_pings.pop(ping_id, None)
            if sent is not None:
                self._rtts.append(now - sent)
        pings.clear()
        if self._rtts:
            self.network_latency = sum(self._rtts) / len(self._rtts) / 2
