"""Wire codec of OptiTrack NatNet (Motive's streaming protocol, UDP, little-endian), protocol 3.x and 4.0/4.1.

Shared by the ``natnet://`` driver (client side) and the NatNet simulator (server side), so both ends agree
on every byte. Layouts (see ``docs/protocol-natnet.md``):

- every datagram: ``<HH`` message id, payload byte count (must equal the datagram's length - 4);
- NAT_CONNECT: ``"Ping\\0"`` (old clients) or the 270-byte block of the 4.x clients with the requested
  protocol version at bytes 265-268;
- SERVERINFO: ``char[256]`` name, ``u8[4]`` application version, ``u8[4]`` NatNet version, then (3.0 and
  later) ``u64`` high-resolution clock frequency, ``u16`` data port, ``u8`` multicast, ``u8[4]`` address;
- MODELDEF: ``i32`` dataset count, per dataset ``i32`` type, [4.1: ``i32`` byte size], the body; a marker
  set body is ``name\\0, i32 n, n x name\\0``;
- FRAMEOFDATA: ``i32`` frame number, then eight (4.1: nine, with assets) lists, each ``i32`` count [4.1:
  ``i32`` byte size], then the suffix (timecode, timestamps, params) and an optional 4-byte end tag.

Decoding a frame indexes it once (:func:`parse_frame`, a handful of ``struct`` calls per list, none per
marker) and reads a marker set's positions with one ``np.frombuffer`` (:func:`markerset_xyz`). Everything a
peer could get wrong raises :class:`NatNetProtocolError` (a ``ValueError``); the caller counts and drops
the datagram.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

COMMAND_PORT = 1510
DATA_PORT = 1511
MULTICAST_ADDRESS = "239.255.42.99"
MAX_PAYLOAD = 0xFFFF  # the header's byte count is a u16
#: protocol versions both ends speak, (major, minor)
VERSIONS: tuple[tuple[int, int], ...] = ((3, 0), (3, 1), (4, 0), (4, 1))
CONNECT_SIZE = 270  # OptiTrack's 4.x Python client; libNatNet 4.4 sends the first 269 bytes
CONNECT_VERSION_OFFSET = 265
END_OF_DATA = b"\0\0\0\0"

HEADER = struct.Struct("<HH")
SERVER_INFO = struct.Struct("<256s4s4sQHB4s")  # 279 bytes, protocol 3.0 and later
SERVER_INFO_OLD = struct.Struct("<256s4s4s")  # 264 bytes, before 3.0
_I32 = struct.Struct("<i")
_I32X2 = struct.Struct("<ii")
_F32 = struct.Struct("<f")
_SUFFIX3 = struct.Struct("<IIdQQQh")  # timecode, subframe, timestamp, 3 hi-res stamps, params
_SUFFIX4 = struct.Struct("<IIdQQQIIh")  # 4.x: + precision timestamp seconds, fraction
_RIGID_BODY_SIZE = 38  # i32 id, 3f pos, 4f quat, f mean error, i16 params (3.0 and later)
_MARKER_SIZE = 12


class MessageId(IntEnum):
    CONNECT = 0
    SERVERINFO = 1
    REQUEST = 2
    RESPONSE = 3
    REQUEST_MODELDEF = 4
    MODELDEF = 5
    REQUEST_FRAMEOFDATA = 6
    FRAMEOFDATA = 7
    MESSAGESTRING = 8
    DISCONNECT = 9
    KEEPALIVE = 10
    DISCONNECTBYTIMEOUT = 11
    ECHO_REQUEST = 12
    ECHO_RESPONSE = 13
    DISCOVERY = 14
    UNRECOGNIZED = 100


class DatasetType(IntEnum):
    MARKERSET = 0
    RIGID_BODY = 1
    SKELETON = 2
    FORCE_PLATE = 3
    DEVICE = 4
    CAMERA = 5
    ASSET = 6


class MarkerParams(IntEnum):
    """Bits of a labelled marker's ``params``."""

    OCCLUDED = 0x01
    POINT_CLOUD_SOLVED = 0x02
    MODEL_SOLVED = 0x04
    HAS_MODEL = 0x08
    UNLABELED = 0x10
    ACTIVE = 0x20


#: one labelled marker (protocol 3.0 and later): id = model id << 16 | member id
LABELED_DTYPE = np.dtype(
    [("id", "<i4"), ("xyz", "<f4", (3,)), ("size", "<f4"), ("params", "<i2"), ("residual", "<f4")]
)
#: one rigid body in a frame (protocol 3.0 and later)
RIGID_BODY_DTYPE = np.dtype(
    [("id", "<i4"), ("xyz", "<f4", (3,)), ("quat", "<f4", (4,)), ("error", "<f4"), ("params", "<i2")]
)
assert LABELED_DTYPE.itemsize == 26 and RIGID_BODY_DTYPE.itemsize == _RIGID_BODY_SIZE


class NatNetProtocolError(ValueError):
    """A datagram that does not follow the NatNet layout (wrong size, count, string ...)."""


def parse_version(text: str) -> tuple[int, int]:
    """``"4.1"`` -> ``(4, 1)``; ``ValueError`` unless it is one of :data:`VERSIONS`."""
    major, sep, minor = text.strip().partition(".")
    if sep and major.isdigit() and minor.isdigit() and (int(major), int(minor)) in VERSIONS:
        return int(major), int(minor)
    known = ", ".join(f"{a}.{b}" for a, b in VERSIONS)
    raise ValueError(f"{text!r} is not a supported NatNet protocol version ({known})")


def _sized(version: tuple[int, int]) -> bool:
    """Do lists and datasets carry their byte size (4.1 and later)?"""
    return version >= (4, 1)


# -- messages ----------------------------------------------------------------------------------------------
def encode_message(message_id: int, payload: bytes = b"") -> bytes:
    """One datagram: header plus ``payload``."""
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"NatNet payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    return HEADER.pack(message_id, len(payload)) + payload


def decode_message(datagram: bytes) -> tuple[int, bytes]:
    """``(message id, payload)`` of a datagram whose header's byte count matches its length."""
    n = len(datagram)
    if n < HEADER.size:
        raise NatNetProtocolError(f"datagram of {n} bytes is shorter than the 4-byte header")
    message_id, size = HEADER.unpack_from(datagram, 0)
    if size != n - HEADER.size:
        raise NatNetProtocolError(f"message {message_id} says {size} payload bytes but carries {n - HEADER.size}")
    return message_id, datagram[HEADER.size :]


def encode_request(text: str) -> bytes:
    """A NAT_REQUEST carrying a command string (``"FrameRate"``, ``"Bitstream,4.1"`` ...)."""
    return encode_message(MessageId.REQUEST, text.encode("utf-8") + b"\0")


def decode_string(payload: bytes) -> str:
    """The text of a string payload up to its first NUL (undecodable bytes replaced; never raises)."""
    return payload.split(b"\0", 1)[0].decode("utf-8", errors="replace")


def encode_connect(version: tuple[int, int] | None = None) -> bytes:
    """NAT_CONNECT: the 270-byte 4.x block asking for ``version``, or ``"Ping\\0"`` when None."""
    if version is None:
        return encode_message(MessageId.CONNECT, b"Ping\0")
    block = bytearray(CONNECT_SIZE)
    block[:4] = b"Ping"
    block[CONNECT_VERSION_OFFSET : CONNECT_VERSION_OFFSET + 4] = bytes((version[0], version[1], 0, 0))
    return encode_message(MessageId.CONNECT, bytes(block))


def decode_connect(payload: bytes) -> tuple[int, int] | None:
    """The protocol version a NAT_CONNECT asks for; None for the short form or an all-zero request."""
    if len(payload) < CONNECT_VERSION_OFFSET + 4:
        return None
    major, minor = payload[CONNECT_VERSION_OFFSET], payload[CONNECT_VERSION_OFFSET + 1]
    if major == 0:
        return None
    return int(major), int(minor)


# -- server info -------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ServerInfo:
    """A SERVERINFO reply. ``data_port`` and the rest are None from a server older than 3.0."""

    name: str
    app_version: tuple[int, int, int, int]
    natnet_version: tuple[int, int, int, int]
    clock_frequency: int | None = None
    data_port: int | None = None
    multicast: bool | None = None
    multicast_address: str | None = None

    @property
    def version(self) -> tuple[int, int]:
        return self.natnet_version[0], self.natnet_version[1]


def _quad(data: bytes) -> tuple[int, int, int, int]:
    return data[0], data[1], data[2], data[3]


def encode_server_info(info: ServerInfo) -> bytes:
    """The SERVERINFO datagram (279-byte payload; the 264-byte form when ``data_port`` is None)."""
    name = info.name.encode("utf-8")[:255].ljust(256, b"\0")
    app, nat = bytes(info.app_version), bytes(info.natnet_version)
    if info.data_port is None:
        return encode_message(MessageId.SERVERINFO, SERVER_INFO_OLD.pack(name, app, nat))
    address = bytes(int(x) for x in (info.multicast_address or MULTICAST_ADDRESS).split("."))
    payload = SERVER_INFO.pack(
        name, app, nat, info.clock_frequency or 0, info.data_port, int(bool(info.multicast)), address
    )
    return encode_message(MessageId.SERVERINFO, payload)


def decode_server_info(payload: bytes) -> ServerInfo:
    """Read a SERVERINFO payload (264 bytes before protocol 3.0, 279 from 3.0 on)."""
    n = len(payload)
    if n < SERVER_INFO_OLD.size:
        raise NatNetProtocolError(f"SERVERINFO of {n} bytes is shorter than {SERVER_INFO_OLD.size}")
    name, app, nat = SERVER_INFO_OLD.unpack_from(payload, 0)
    text = decode_string(name)
    if nat[0] < 3:
        return ServerInfo(text, _quad(app), _quad(nat))
    if n != SERVER_INFO.size:
        raise NatNetProtocolError(f"SERVERINFO for protocol {nat[0]}.{nat[1]} has {n} bytes, expected 279")
    _, _, _, freq, port, mcast, addr = SERVER_INFO.unpack_from(payload, 0)
    return ServerInfo(text, _quad(app), _quad(nat), freq, port, bool(mcast), ".".join(str(b) for b in addr))


# -- model definitions -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ModelDef:
    """Marker sets of a MODELDEF, ``{name: marker names}`` in file order.

    ``unread`` names the dataset types that stopped the reading before the end (at protocol 3.x/4.0 a
    force plate or device description cannot be skipped without a full parser); the marker sets listed
    before it are still valid.
    """

    markersets: dict[str, tuple[str, ...]]
    unread: int | None = None


def encode_modeldef(markersets: Sequence[tuple[str, Sequence[str]]], version: tuple[int, int]) -> bytes:
    """The MODELDEF datagram describing ``markersets`` [(name, marker names)] at ``version``."""
    parts = [_I32.pack(len(markersets))]
    for name, labels in markersets:
        body = b"".join([_z(name), _I32.pack(len(labels))] + [_z(x) for x in labels])
        parts.append(_I32X2.pack(DatasetType.MARKERSET, len(body)) if _sized(version)
                     else _I32.pack(DatasetType.MARKERSET))
        parts.append(body)
    return encode_message(MessageId.MODELDEF, b"".join(parts))


def _z(text: str) -> bytes:
    return text.encode("utf-8") + b"\0"


def _cstr(p: bytes, pos: int, end: int) -> tuple[str, int]:
    """The NUL-terminated string at ``pos`` (before ``end``) and the offset after it."""
    z = p.find(b"\0", pos, end)
    if z < 0:
        raise _bad("string without a NUL terminator", pos)
    return p[pos:z].decode("utf-8", errors="replace"), z + 1


def _count(p: bytes, pos: int, end: int, item: int, what: str) -> tuple[int, int]:
    """An i32 count of ``item``-byte (at least) records that must fit before ``end``; offset after it."""
    (n,) = _I32.unpack_from(p, pos)
    pos += 4
    if n < 0 or n * item > end - pos:
        raise _bad(f"{what} {n} does not fit in the {end - pos} bytes left", pos)
    return n, pos


def _skip_rigid_body_description(p: bytes, pos: int, end: int, version: tuple[int, int]) -> int:
    _, pos = _cstr(p, pos, end)  # name, then i32 id, i32 parent, 3f offset
    n, pos = _count(p, pos + 20, end, 16, "rigid body marker count")
    pos += 16 * n  # n x 3f positions, n x i32 active labels
    for _ in range(n if version[0] >= 4 else 0):
        _, pos = _cstr(p, pos, end)  # marker names (4.0 and later)
    return pos


def _markerset_description(p: bytes, pos: int, end: int) -> tuple[str, tuple[str, ...], int]:
    name, pos = _cstr(p, pos, end)
    n, pos = _count(p, pos, end, 1, f"marker count of {name!r}")
    labels = []
    for _ in range(n):
        label, pos = _cstr(p, pos, end)
        labels.append(label)
    if len(set(labels)) != n:
        raise _bad(f"marker set {name!r} lists a marker name twice", pos)
    return name, tuple(labels), pos


def decode_modeldef(payload: bytes, version: tuple[int, int]) -> ModelDef:
    """Read the marker sets of a MODELDEF payload; other datasets are skipped (see :class:`ModelDef`)."""
    try:
        return _decode_modeldef(payload, version)
    except struct.error as exc:
        raise NatNetProtocolError(f"model definition ends inside a field ({exc})") from None


def _decode_modeldef(p: bytes, version: tuple[int, int]) -> ModelDef:
    n = len(p)
    count, pos = _count(p, 0, n, 4, "dataset count")
    sets: dict[str, tuple[str, ...]] = {}
    for i in range(count):
        (kind,) = _I32.unpack_from(p, pos)
        pos += 4
        if _sized(version):
            size, pos = _count(p, pos, n, 1, f"dataset {i + 1} byte size")
            if kind == DatasetType.MARKERSET:
                name, labels, used = _markerset_description(p, pos, pos + size)
                if used != pos + size:
                    raise _bad(f"marker set {name!r} says {size} bytes, uses {used - pos}", pos)
                sets[name] = labels
            pos += size
        elif kind == DatasetType.MARKERSET:
            name, labels, pos = _markerset_description(p, pos, n)
            sets[name] = labels
        elif kind == DatasetType.RIGID_BODY:
            pos = _skip_rigid_body_description(p, pos, n, version)
        elif kind == DatasetType.SKELETON:
            _, pos = _cstr(p, pos, n)
            bodies, pos = _count(p, pos + 4, n, 24, "skeleton rigid body count")
            for _ in range(bodies):
                pos = _skip_rigid_body_description(p, pos, n, version)
        elif kind == DatasetType.CAMERA:
            _, pos = _cstr(p, pos, n)
            pos += 28  # 3f position, 4f orientation
        else:
            return ModelDef(sets, unread=kind)
        if pos > n:
            raise _bad(f"dataset {i + 1} runs past the end", pos)
    if pos != n:
        raise _bad(f"{n - pos} bytes follow the last of {count} datasets", pos)
    return ModelDef(sets)


def _bad(what: str, pos: int) -> NatNetProtocolError:
    return NatNetProtocolError(f"{what} at offset {pos}")


# -- frames ------------------------------------------------------------------------------------------------
@dataclass(slots=True)
class Frame:
    """A FRAMEOFDATA, indexed: ``markersets`` maps a name to ``(offset of its first x, marker count)``.

    ``labeled`` is a read-only ``LABELED_DTYPE`` view into the payload. ``stamps`` are the high-resolution
    camera mid-exposure, data received and transmit clock values; ``precision`` the 4.x precision
    timestamp ``(seconds, fraction)`` or None.
    """

    frame_number: int
    markersets: dict[str, tuple[int, int]]
    labeled: np.ndarray
    timecode: int
    subframe: int
    timestamp: float
    stamps: tuple[int, int, int]
    precision: tuple[int, int] | None
    params: int


def _fixed_list(p: bytes, pos: int, sized: bool, item: int, what: str) -> tuple[int, int]:
    """A list of ``item``-byte records at ``pos``: (count, offset after it)."""
    if sized:
        count, size = _I32X2.unpack_from(p, pos)
        pos += 8
        if count < 0 or size != count * item:
            raise _bad(f"{what} list of {count} records says {size} bytes ({item} each)", pos)
    else:
        (count,) = _I32.unpack_from(p, pos)
        pos += 4
        if count < 0:
            raise _bad(f"{what} count {count}", pos)
    end = pos + count * item
    if end > len(p):
        raise _bad(f"{count} {what} records run past the end", pos)
    return count, end


def _sized_skip(p: bytes, pos: int, what: str) -> int:
    """Skip a 4.1 list by its byte size: the offset after it."""
    count, size = _I32X2.unpack_from(p, pos)
    pos += 8
    if count < 0 or size < 0 or pos + size > len(p):
        raise _bad(f"{what} list of {count} says {size} bytes", pos)
    return pos + size


def _skip_channels(p: bytes, pos: int, what: str) -> int:
    """Skip a 3.x/4.0 force plate or device list: id, channel count, per channel frame count + floats."""
    (count,) = _I32.unpack_from(p, pos)
    pos += 4
    if count < 0 or count > len(p):
        raise _bad(f"{what} count {count}", pos)
    for _ in range(count):
        _, channels = _I32X2.unpack_from(p, pos)
        pos += 8
        if channels < 0 or channels > len(p):
            raise _bad(f"{what} channel count {channels}", pos)
        for _ in range(channels):
            (frames,) = _I32.unpack_from(p, pos)
            pos += 4 + 4 * frames
            if frames < 0 or pos > len(p):
                raise _bad(f"{what} channel of {frames} samples", pos)
    return pos


def parse_frame(payload: bytes, version: tuple[int, int]) -> Frame:
    """Index a FRAMEOFDATA payload of protocol ``version``. Raises :class:`NatNetProtocolError`.

    A few ``struct`` calls per list and one per marker set; fixed-size reads past the end surface as
    ``struct.error`` and become a protocol error.
    """
    try:
        return _parse_frame(payload, version >= (4, 1), version[0] >= 4)
    except struct.error as exc:
        raise NatNetProtocolError(f"frame ends inside a field ({exc})") from None


def _parse_frame(p: bytes, sized: bool, v4: bool) -> Frame:
    n = len(p)
    (frame_number,) = _I32.unpack_from(p, 0)
    pos = 4
    if sized:
        count, size = _I32X2.unpack_from(p, pos)
        pos += 8
        end = pos + size
    else:
        (count,) = _I32.unpack_from(p, pos)
        pos += 4
        end = -1
    if count < 0 or count > n:
        raise _bad(f"marker set count {count}", pos)
    sets: dict[str, tuple[int, int]] = {}
    for _ in range(count):
        name, pos = _cstr(p, pos, n)
        (m,) = _I32.unpack_from(p, pos)
        pos += 4
        if m < 0 or pos + _MARKER_SIZE * m > n:
            raise _bad(f"marker set {name!r} of {m} markers runs past the end", pos)
        sets[name] = (pos, m)
        pos += _MARKER_SIZE * m
    if sized and pos != end:
        raise _bad(f"marker set list ends here, its byte size says {end}", pos)
    _, pos = _fixed_list(p, pos, sized, _MARKER_SIZE, "unlabeled marker")
    _, pos = _fixed_list(p, pos, sized, _RIGID_BODY_SIZE, "rigid body")
    if sized:
        pos = _sized_skip(p, pos, "skeleton")
        pos = _sized_skip(p, pos, "asset")
    else:
        (count,) = _I32.unpack_from(p, pos)
        pos += 4
        if count < 0 or count > n:
            raise _bad(f"skeleton count {count}", pos)
        for _ in range(count):
            (bodies,) = _I32.unpack_from(p, pos + 4)
            pos += 8 + _RIGID_BODY_SIZE * bodies
            if bodies < 0 or pos > n:
                raise _bad(f"skeleton of {bodies} rigid bodies runs past the end", pos)
    count, pos = _fixed_list(p, pos, sized, LABELED_DTYPE.itemsize, "labeled marker")
    labeled = np.frombuffer(p, dtype=LABELED_DTYPE, count=count, offset=pos - count * LABELED_DTYPE.itemsize)
    if sized:
        pos = _sized_skip(p, pos, "force plate")
        pos = _sized_skip(p, pos, "device")
    else:
        pos = _skip_channels(p, pos, "force plate")
        pos = _skip_channels(p, pos, "device")
    suffix = _SUFFIX4 if v4 else _SUFFIX3
    values = suffix.unpack_from(p, pos)
    rest = n - pos - suffix.size
    if rest not in (0, len(END_OF_DATA)):
        raise _bad(f"{rest} bytes follow the frame suffix (expected none or a 4-byte end tag)", pos)
    precision = (int(values[6]), int(values[7])) if v4 else None
    return Frame(frame_number, sets, labeled, values[0], values[1], values[2], (values[3], values[4], values[5]),
                 precision, values[-1])


def markerset_xyz(payload: bytes, offset: int, count: int) -> np.ndarray:
    """(count, 3) float32 read-only view of a marker set's positions (as :func:`parse_frame` indexed them)."""
    return np.frombuffer(payload, dtype="<f4", count=count * 3, offset=offset).reshape(count, 3)


def _list_bytes(count: int, body: bytes, sized: bool) -> bytes:
    return (_I32X2.pack(count, len(body)) if sized else _I32.pack(count)) + body


def _channels(items: Iterable[tuple[int, Sequence[np.ndarray]]]) -> tuple[int, bytes]:
    parts, n = [], 0
    for ident, channels in items:
        n += 1
        parts.append(_I32X2.pack(ident, len(channels)))
        for ch in channels:
            values = np.asarray(ch, dtype="<f4")
            parts.append(_I32.pack(len(values)) + values.tobytes())
    return n, b"".join(parts)


def labeled_markers(xyz: np.ndarray, model_id: int = 1, size: float = 0.012) -> np.ndarray:
    """Labelled-marker records for one marker set: id ``model_id << 16 | k + 1``, OCCLUDED where ``xyz``
    has a NaN (position sent as 0), else MODEL_SOLVED. ``xyz`` (n, 3) in the stream's units."""
    xyz = np.asarray(xyz, dtype=np.float64)
    missing = ~np.isfinite(xyz).all(axis=1)
    out = np.zeros(len(xyz), dtype=LABELED_DTYPE)
    out["id"] = (model_id << 16) | np.arange(1, len(xyz) + 1)
    out["xyz"] = np.where(missing[:, None], 0.0, xyz)
    out["size"] = size
    out["params"] = np.where(missing, MarkerParams.OCCLUDED | MarkerParams.HAS_MODEL,
                             MarkerParams.MODEL_SOLVED | MarkerParams.HAS_MODEL)
    return out


def encode_frame(
    frame_number: int,
    markersets: Sequence[tuple[str, np.ndarray]],
    version: tuple[int, int],
    *,
    labeled: np.ndarray | None = None,
    unlabeled: np.ndarray | None = None,
    rigid_bodies: np.ndarray | None = None,
    skeletons: Sequence[tuple[int, np.ndarray]] = (),
    force_plates: Sequence[tuple[int, Sequence[np.ndarray]]] = (),
    devices: Sequence[tuple[int, Sequence[np.ndarray]]] = (),
    timestamp: float = 0.0,
    timecode: tuple[int, int] = (0, 0),
    stamps: tuple[int, int, int] = (0, 0, 0),
    precision: tuple[int, int] = (0, 0),
    params: int = 0,
    end_tag: bool = True,
) -> bytes:
    """A whole FRAMEOFDATA datagram at ``version``.

    Args:
        markersets: [(name, (n, 3) positions)]; NaN coordinates are sent as float32 NaN.
        labeled: ``LABELED_DTYPE`` records (see :func:`labeled_markers`); none by default.
        unlabeled: (n, 3) legacy "other" markers; rigid_bodies: ``RIGID_BODY_DTYPE`` records.
        skeletons: [(id, ``RIGID_BODY_DTYPE`` records)]; force_plates, devices: [(id, [channel samples])].
        end_tag: append the 4-byte end-of-data tag libNatNet expects.
    """
    sized = _sized(version)
    ms = b"".join(
        name.encode("utf-8") + b"\0" + _I32.pack(len(xyz)) + np.asarray(xyz, dtype="<f4").tobytes()
        for name, xyz in markersets
    )
    other = np.zeros((0, 3), "<f4") if unlabeled is None else np.asarray(unlabeled, dtype="<f4")
    rbs = np.zeros(0, RIGID_BODY_DTYPE) if rigid_bodies is None else np.asarray(rigid_bodies, RIGID_BODY_DTYPE)
    lab = np.zeros(0, LABELED_DTYPE) if labeled is None else np.asarray(labeled, LABELED_DTYPE)
    skel = b"".join(_I32X2.pack(i, len(b)) + np.asarray(b, RIGID_BODY_DTYPE).tobytes() for i, b in skeletons)
    parts = [
        _I32.pack(frame_number),
        _list_bytes(len(markersets), ms, sized),
        _list_bytes(len(other), other.tobytes(), sized),
        _list_bytes(len(rbs), rbs.tobytes(), sized),
        _list_bytes(len(skeletons), skel, sized),
    ]
    if sized:
        parts.append(_list_bytes(0, b"", sized))  # assets
    parts.append(_list_bytes(len(lab), lab.tobytes(), sized))
    for items in (force_plates, devices):
        n, body = _channels(items)
        parts.append(_list_bytes(n, body, sized))
    if version[0] >= 4:
        parts.append(_SUFFIX4.pack(timecode[0], timecode[1], timestamp, *stamps, *precision, params))
    else:
        parts.append(_SUFFIX3.pack(timecode[0], timecode[1], timestamp, *stamps, params))
    if end_tag:
        parts.append(END_OF_DATA)
    return encode_message(MessageId.FRAMEOFDATA, b"".join(parts))


def encode_frame_rate(rate: float) -> bytes:
    """The NAT_RESPONSE to ``FrameRate``: one float32."""
    return encode_message(MessageId.RESPONSE, _F32.pack(rate))


def decode_frame_rate(payload: bytes) -> float:
    """The rate in a NAT_RESPONSE to ``FrameRate``; must be 4 bytes holding a positive finite float."""
    if len(payload) != 4:
        raise NatNetProtocolError(f"FrameRate response has {len(payload)} bytes, expected 4")
    (rate,) = _F32.unpack(payload)
    if not (rate > 0 and np.isfinite(rate)):
        raise NatNetProtocolError(f"FrameRate response {rate} is not a positive rate")
    return float(rate)
