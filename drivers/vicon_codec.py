"""Vicon DataStream ("CGStream") wire codec, shared by the ``vicon`` driver and the Vicon simulator.

Bytes only, no sockets. Every packet, in both directions, is::

    u32 0x1a2b0001 ("Objects") | u32 body_len | body
    body = object*, object = u32 enum | u32 payload_len | payload

All values are little-endian with no padding (the SDK memcpys native x86/ARM types). Strings are
``u32 length + bytes``, vectors and sets ``u32 count + elements``, maps ``u32 count + (key, value)*``.
The layouts follow ``docs/protocol-vicon.md`` (facts from the SDK 1.11 client source).

- :class:`PacketReader` frames a TCP byte stream into packet bodies (``data_received(bytes)`` yields them);
  a wrong packet id or an oversized length raises :class:`FramingError` (the stream is lost: reconnect).
- :func:`split_objects` cuts a body into ``(enum, payload)`` pairs; ``decode_*`` turn payloads into values;
  ``encode_*`` build payloads; :func:`encode_packet` wraps objects into a packet.
- Marker records decode with one ``np.frombuffer`` on :data:`LABELED_RECON` / :data:`UNLABELED_RECON`.

Any malformed payload raises :class:`CodecError` (a ``ValueError``); trailing bytes inside an object are
allowed and ignored, exactly as the SDK reader does, so servers may extend payloads.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

# -- enums (CGStream Enum.h) ---------------------------------------------------------------------------
PACKET_ID = 0x1A2B0001  # "Objects"
OBJECT_ENUMS = 100001
REQUEST_FRAME = 100002
KEEP_ALIVE = 100003
CONTENTS = 100004
START_MULTICAST = 100005
STOP_MULTICAST = 100006
FILTER = 100007
REQUEST_NEXT_FRAME = 100008

STREAM_INFO = 1
SUBJECT_INFO = 2
DEVICE_INFO = 3
CHANNEL_INFO = 4
FRAME_INFO = 5
LABELED_RECONS = 6
UNLABELED_RECONS = 7
LOCAL_SEGMENTS = 8
GLOBAL_SEGMENTS = 9
CAMERA_INFO = 14
FORCE_PLATE_INFO = 20
TIMECODE = 23
LATENCY_INFO = 26
SUBJECT_TOPOLOGY = 28
SUBJECT_SCALE = 28001
SUBJECT_HEALTH = 29
CHANNEL_INFO_EXTRA = 34
HARDWARE_FRAME_INFO = 36
APPLICATION_INFO = 37
DEVICE_INFO_EXTRA = 38
FRAME_RATE_INFO = 39
OBJECT_QUALITY = 40
PING = 42
LIGHTWEIGHT_SEGMENTS = 901

#: objects the client keeps in its "static" set (rebuilt from any packet that holds one of them)
STATIC_ENUMS = frozenset(
    {
        STREAM_INFO, APPLICATION_INFO, SUBJECT_INFO, SUBJECT_TOPOLOGY, SUBJECT_SCALE, SUBJECT_HEALTH,
        OBJECT_QUALITY, CAMERA_INFO, DEVICE_INFO, DEVICE_INFO_EXTRA, CHANNEL_INFO, CHANNEL_INFO_EXTRA,
        FORCE_PLATE_INFO,
    }
)  # fmt: skip
#: objects of the per-frame "dynamic" set; a packet holding one of them is a frame
DYNAMIC_ENUMS = frozenset(
    {
        FRAME_INFO, HARDWARE_FRAME_INFO, TIMECODE, LATENCY_INFO, LABELED_RECONS, UNLABELED_RECONS,
        LOCAL_SEGMENTS, GLOBAL_SEGMENTS, LIGHTWEIGHT_SEGMENTS, FRAME_RATE_INFO, 10, 11, 12, 13,
    }
)  # fmt: skip

CLOCK_HZ = 135_000_000  # StreamInfo.FramePeriod ticks
NO_FRAME = 0xFFFFFFFF  # FrameID meaning "no data"
DEFAULT_PORT = 801
MAX_PACKET = 16 * 1024 * 1024  # bigger bodies are taken as lost framing

HEADER = struct.Struct("<II")
U8 = struct.Struct("<B")
U32 = struct.Struct("<I")
U64 = struct.Struct("<Q")
I64 = struct.Struct("<q")
F64 = struct.Struct("<d")
# 17 bytes, wire order: H M S Frames Subframe SubframesPerFrame Standard UserBits FieldFlag
TIMECODE_STRUCT = struct.Struct("<BBBBHHIIB")
SEGMENT_HEAD = struct.Struct("<II6f")  # ParentID, SegmentID, Bounds[6] (then the name)
ATTACHMENT = struct.Struct("<II")

#: one LabeledRecon, 116 bytes
LABELED_RECON = np.dtype(
    [("subject", "<u4"), ("marker", "<u4"), ("radius", "<f8"), ("pos", "<f8", (3,)),
     ("cov", "<f8", (9,)), ("trajectory", "<u4")]
)  # fmt: skip
#: one UnlabeledRecon, 108 bytes
UNLABELED_RECON = np.dtype(
    [("radius", "<f8"), ("pos", "<f8", (3,)), ("cov", "<f8", (9,)), ("trajectory", "<u4")]
)
assert LABELED_RECON.itemsize == 116 and UNLABELED_RECON.itemsize == 108


class CodecError(ValueError):
    """A payload or packet that does not follow the CGStream layouts."""


class FramingError(CodecError):
    """The byte stream lost packet framing (wrong packet id or impossible length); reconnect."""


# -- framing -------------------------------------------------------------------------------------------
class PacketReader:
    """Cuts a TCP byte stream into packet bodies.

    ``data_received(data)`` appends to an internal ``bytearray`` and yields every complete body (as
    ``bytes``); a partial packet stays buffered for the next call, and so do packets not yet consumed if
    the caller stops iterating early. The buffer never holds more than one packet plus one read.
    """

    def __init__(self, max_packet: int = MAX_PACKET) -> None:
        self.max_packet = max_packet
        self._buf = bytearray()
        self._pos = 0
        self.packets = 0

    def reset(self) -> None:
        self._buf.clear()
        self._pos = 0

    @property
    def buffered(self) -> int:
        return len(self._buf) - self._pos

    def feed(self, data: bytes | bytearray | memoryview) -> None:
        if self._pos and self._pos == len(self._buf):
            self._buf.clear()
            self._pos = 0
        self._buf += data

    def data_received(self, data: bytes | bytearray | memoryview) -> Iterator[bytes]:
        """Buffer ``data`` and yield the complete packet bodies; ``FramingError`` on lost framing."""
        self.feed(data)
        return self.iter_packets()

    def iter_packets(self) -> Iterator[bytes]:
        while (body := self.next_packet()) is not None:
            yield body

    def next_packet(self) -> bytes | None:
        buf, pos = self._buf, self._pos
        if len(buf) - pos < 8:
            self._compact()
            return None
        packet_id, length = HEADER.unpack_from(buf, pos)
        if packet_id != PACKET_ID:
            raise FramingError(f"packet id 0x{packet_id:08x} is not Objects (0x{PACKET_ID:08x})")
        if length > self.max_packet:
            raise FramingError(f"packet body of {length} bytes exceeds the {self.max_packet} byte limit")
        end = pos + 8 + length
        if len(buf) < end:
            self._compact()
            return None
        body = bytes(buf[pos + 8 : end])
        self._pos = end
        self.packets += 1
        return body

    def _compact(self) -> None:
        if self._pos:
            del self._buf[: self._pos]
            self._pos = 0


def split_objects(body: bytes | memoryview) -> list[tuple[int, memoryview]]:
    """``[(enum, payload), ...]`` of a packet body; ``CodecError`` if an object overruns the body."""
    view = memoryview(body)
    out: list[tuple[int, memoryview]] = []
    pos, n = 0, len(view)
    while pos < n:
        if n - pos < 8:
            raise CodecError(f"{n - pos} stray byte(s) at the end of a packet")
        enum, length = HEADER.unpack_from(view, pos)
        pos += 8
        if length > n - pos:
            raise CodecError(f"object {enum} claims {length} bytes, only {n - pos} left in the packet")
        out.append((enum, view[pos : pos + length]))
        pos += length
    return out


def encode_object(enum: int, payload: bytes) -> bytes:
    return HEADER.pack(enum, len(payload)) + payload


def encode_packet(objects: Iterable[tuple[int, bytes]]) -> bytes:
    """A whole packet (header included) from ``(enum, payload)`` pairs."""
    body = b"".join(encode_object(e, p) for e, p in objects)
    return HEADER.pack(PACKET_ID, len(body)) + body


# -- a cursor for variable-length payloads ------------------------------------------------------------
class _Cursor:
    __slots__ = ("view", "pos")

    def __init__(self, payload: bytes | memoryview) -> None:
        self.view = memoryview(payload)
        self.pos = 0

    def take(self, st: struct.Struct) -> tuple:
        if self.pos + st.size > len(self.view):
            raise CodecError(f"payload too short: need {st.size} byte(s) at offset {self.pos}")
        values = st.unpack_from(self.view, self.pos)
        self.pos += st.size
        return values

    def u32(self) -> int:
        return int(self.take(U32)[0])

    def count(self, item_size: int) -> int:
        n = self.u32()
        if n * item_size > len(self.view) - self.pos:
            raise CodecError(f"count {n} does not fit in the {len(self.view) - self.pos} remaining byte(s)")
        return n

    def string(self) -> str:
        n = self.count(1)
        raw = bytes(self.view[self.pos : self.pos + n])
        self.pos += n
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            return raw.decode("latin-1")


def _string(text: str) -> bytes:
    raw = text.encode("utf-8")
    return U32.pack(len(raw)) + raw


def _u32_set(values: Iterable[int]) -> bytes:
    items = sorted(set(values))
    return U32.pack(len(items)) + struct.pack(f"<{len(items)}I", *items)


def _read_u32_set(cur: _Cursor) -> frozenset[int]:
    n = cur.count(4)
    values = struct.unpack_from(f"<{n}I", cur.view, cur.pos)
    cur.pos += 4 * n
    return frozenset(values)


# -- control objects -----------------------------------------------------------------------------------
def encode_object_enums(enums: Iterable[int]) -> bytes:
    return _u32_set(enums)


def decode_object_enums(payload: bytes | memoryview) -> frozenset[int]:
    return _read_u32_set(_Cursor(payload))


def encode_request_frame(streaming: bool) -> bytes:
    return U8.pack(1 if streaming else 0)


def decode_request_frame(payload: bytes | memoryview) -> bool:
    return bool(_Cursor(payload).take(U8)[0])


def encode_u32(value: int) -> bytes:
    """RequestNextFrame, FrameInfo and HardwareFrameInfo are one u32."""
    return U32.pack(value)


def decode_u32(payload: bytes | memoryview) -> int:
    if len(payload) < 4:
        raise CodecError(f"payload too short: need 4 bytes, got {len(payload)}")
    return int(U32.unpack_from(payload)[0])


def encode_ping(ping_id: int) -> bytes:
    return U64.pack(ping_id)


def decode_ping(payload: bytes | memoryview) -> int:
    return int(_Cursor(payload).take(U64)[0])


@dataclass(frozen=True)
class Contents:
    """What a packet holds (``table``: enum -> count, unused by the SDK) and which statics are unchanged."""

    table: Mapping[int, int]
    unchanged: frozenset[int]


def encode_contents(table: Mapping[int, int], unchanged: Iterable[int] = ()) -> bytes:
    items = sorted(table.items())
    flat = [v for kv in items for v in kv]
    return U32.pack(len(items)) + struct.pack(f"<{2 * len(items)}I", *flat) + _u32_set(unchanged)


def decode_contents(payload: bytes | memoryview) -> Contents:
    cur = _Cursor(payload)
    n = cur.count(8)
    flat = struct.unpack_from(f"<{2 * n}I", cur.view, cur.pos)
    cur.pos += 8 * n
    table = dict(zip(flat[0::2], flat[1::2], strict=True))
    return Contents(table, _read_u32_set(cur))


# -- static objects ------------------------------------------------------------------------------------
def encode_stream_info(frame_period: int) -> bytes:
    return I64.pack(frame_period)


def decode_stream_info(payload: bytes | memoryview) -> int:
    """FramePeriod in 135 MHz ticks."""
    return int(_Cursor(payload).take(I64)[0])


def frame_period(rate: float) -> int:
    """StreamInfo.FramePeriod for a frame rate in Hz (e.g. 100 Hz -> 1 350 000)."""
    if not rate > 0:
        raise CodecError(f"frame rate must be positive, got {rate}")
    return int(round(CLOCK_HZ / rate))


def rate_of(period: int) -> float:
    """Frame rate of a FramePeriod, 0.0 when the period is not positive (as the SDK reports it)."""
    return CLOCK_HZ / period if period > 0 else 0.0


def encode_application_info(y_up: bool) -> bytes:
    return struct.pack("<b", 1 if y_up else 0)


def decode_application_info(payload: bytes | memoryview) -> int:
    """AxisOrientation: 0 Z-up, 1 Y-up."""
    return int(_Cursor(payload).take(struct.Struct("<b"))[0])


@dataclass(frozen=True)
class Segment:
    parent: int  # 0 = root
    segment: int
    name: str
    bounds: tuple[float, ...] = (0.0,) * 6


@dataclass(frozen=True)
class SubjectInfo:
    """One subject: its markers ``(marker_id, name)``, segments and marker->segment attachments."""

    subject_id: int
    name: str
    markers: tuple[tuple[int, str], ...]
    segments: tuple[Segment, ...] = ()
    attachments: tuple[tuple[int, int], ...] = ()


def encode_subject_info(info: SubjectInfo) -> bytes:
    parts = [U32.pack(info.subject_id), _string(info.name), U32.pack(len(info.segments))]
    for seg in info.segments:
        parts += [SEGMENT_HEAD.pack(seg.parent, seg.segment, *seg.bounds), _string(seg.name)]
    parts.append(U32.pack(len(info.markers)))
    for marker_id, name in info.markers:
        parts += [U32.pack(marker_id), _string(name)]
    parts.append(U32.pack(len(info.attachments)))
    parts += [ATTACHMENT.pack(m, s) for m, s in info.attachments]
    return b"".join(parts)


def decode_subject_info(payload: bytes | memoryview) -> SubjectInfo:
    cur = _Cursor(payload)
    subject_id = cur.u32()
    name = cur.string()
    segments = []
    for _ in range(cur.count(SEGMENT_HEAD.size + 4)):
        parent, seg_id, *bounds = cur.take(SEGMENT_HEAD)
        segments.append(Segment(parent, seg_id, cur.string(), tuple(bounds)))
    markers = []
    for _ in range(cur.count(8)):
        marker_id = cur.u32()
        markers.append((marker_id, cur.string()))
    attachments = [cur.take(ATTACHMENT) for _ in range(cur.count(ATTACHMENT.size))]
    return SubjectInfo(subject_id, name, tuple(markers), tuple(segments), tuple(attachments))


def encode_object_quality(subject_id: int, quality: float) -> bytes:
    return struct.pack("<Id", subject_id, quality)


def decode_object_quality(payload: bytes | memoryview) -> tuple[int, float]:
    sid, q = _Cursor(payload).take(struct.Struct("<Id"))
    return int(sid), float(q)


def encode_subject_health(subject_id: int, marker_error_mm: float, health: float) -> bytes:
    return struct.pack("<Idd", subject_id, marker_error_mm, health)


def decode_subject_health(payload: bytes | memoryview) -> tuple[int, float, float]:
    sid, err, health = _Cursor(payload).take(struct.Struct("<Idd"))
    return int(sid), float(err), float(health)


# -- dynamic objects -----------------------------------------------------------------------------------
def encode_labeled_recons(records: np.ndarray) -> bytes:
    """``records``: structured array of :data:`LABELED_RECON`, shape (n,)."""
    arr = np.ascontiguousarray(records, dtype=LABELED_RECON)
    return U32.pack(arr.shape[0]) + arr.tobytes()


def decode_labeled_recons(payload: bytes | memoryview) -> np.ndarray:
    """(n,) read-only structured array of :data:`LABELED_RECON`, a view of ``payload`` (one frombuffer)."""
    return _records(payload, LABELED_RECON)


def encode_unlabeled_recons(records: np.ndarray) -> bytes:
    arr = np.ascontiguousarray(records, dtype=UNLABELED_RECON)
    return U32.pack(arr.shape[0]) + arr.tobytes()


def decode_unlabeled_recons(payload: bytes | memoryview) -> np.ndarray:
    """(n,) structured array of :data:`UNLABELED_RECON`."""
    return _records(payload, UNLABELED_RECON)


def _records(payload: bytes | memoryview, dtype: np.dtype) -> np.ndarray:
    if len(payload) < 4:
        raise CodecError("record vector shorter than its count")
    n = U32.unpack_from(payload, 0)[0]
    if n * dtype.itemsize > len(payload) - 4:
        raise CodecError(f"{n} records of {dtype.itemsize} bytes do not fit in {len(payload) - 4} bytes")
    return np.frombuffer(payload, dtype=dtype, count=n, offset=4)


def labeled_records(subject_ids: np.ndarray, marker_ids: np.ndarray, positions: np.ndarray,
                    radius: float = 0.0) -> np.ndarray:  # fmt: skip
    """Build LabeledRecon records. Shapes: ids (n,), positions (n, 3) mm."""
    rec = np.zeros(len(marker_ids), dtype=LABELED_RECON)
    rec["subject"] = subject_ids
    rec["marker"] = marker_ids
    rec["radius"] = radius
    rec["pos"] = positions
    rec["trajectory"] = marker_ids
    return rec


# Timecode standards on the wire
TC_PAL, TC_NTSC, TC_NTSC_DROP, TC_FILM, TC_NTSC_FILM, TC_ATSC, TC_NONE = 0, 1, 2, 3, 4, 5, 0xFFFFFFFF


@dataclass(frozen=True)
class Timecode:
    hours: int
    minutes: int
    seconds: int
    frames: int
    subframe: int = 0
    subframes_per_frame: int = 1
    standard: int = TC_NONE
    user_bits: int = 0
    field: int = 0


def encode_timecode(tc: Timecode) -> bytes:
    return TIMECODE_STRUCT.pack(
        tc.hours, tc.minutes, tc.seconds, tc.frames, tc.subframe, tc.subframes_per_frame,
        tc.standard, tc.user_bits, tc.field,
    )  # fmt: skip


def decode_timecode(payload: bytes | memoryview) -> Timecode:
    return Timecode(*_Cursor(payload).take(TIMECODE_STRUCT))


def encode_latency_info(samples: Sequence[tuple[str, float]]) -> bytes:
    return U32.pack(len(samples)) + b"".join(_string(n) + F64.pack(s) for n, s in samples)


def decode_latency_info(payload: bytes | memoryview) -> tuple[tuple[str, float], ...]:
    """``((name, seconds), ...)``."""
    cur = _Cursor(payload)
    out = []
    for _ in range(cur.count(12)):
        name = cur.string()
        out.append((name, float(cur.take(F64)[0])))
    return tuple(out)


def encode_frame_rate_info(rates: Mapping[str, float]) -> bytes:
    return U32.pack(len(rates)) + b"".join(_string(k) + F64.pack(v) for k, v in rates.items())


def decode_frame_rate_info(payload: bytes | memoryview) -> dict[str, float]:
    return dict(decode_latency_info(payload))  # the same layout: (string, f64)*
