"""The session messages of OptiTrack NatNet (Motive's streaming protocol, UDP, little-endian), protocol 3.x
and 4.0/4.1: handshake, requests and responses, model definitions.

Shared by the ``natnet://`` driver (client side) and the NatNet simulator (server side), so both ends agree
on every byte. The datagram header, message ids and the error are :mod:`.wire`; FRAMEOFDATA is
:mod:`.frames`. Layouts (see ``docs/protocol-natnet.md``):

- NAT_CONNECT: ``"Ping\\0"`` (old clients) or the 270-byte block of the 4.x clients with the requested
  protocol version at bytes 265-268;
- SERVERINFO: ``char[256]`` name, ``u8[4]`` application version, ``u8[4]`` NatNet version, then (3.0 and
  later) ``u64`` high-resolution clock frequency, ``u16`` data port, ``u8`` multicast, ``u8[4]`` address;
- MODELDEF: ``i32`` dataset count, per dataset ``i32`` type, [4.1: ``i32`` byte size], the body; a marker
  set body is ``name\\0, i32 n, n x name\\0``;
- NAT_ECHOREQUEST: ``u64`` token chosen by the client; NAT_ECHORESPONSE: that ``u64`` token echoed, then the
  server's ``u64`` high-resolution clock tick at which the request arrived (16 bytes);

Everything a peer could get wrong raises :class:`NatNetProtocolError` (a ``ValueError``); the caller counts
and drops the datagram.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from .wire import (
    I32,
    I32X2,
    MessageId,
    NatNetProtocolError,
    encode_message,
    lists_sized,
    protocol_error,
    read_cstr,
    zstr,
)

COMMAND_PORT = 1510
DATA_PORT = 1511
MULTICAST_ADDRESS = "239.255.42.99"
#: protocol versions both ends speak, (major, minor)
VERSIONS: tuple[tuple[int, int], ...] = ((3, 0), (3, 1), (4, 0), (4, 1))
CONNECT_SIZE = 270  # OptiTrack's 4.x Python client; libNatNet 4.4 sends the first 269 bytes
CONNECT_VERSION_OFFSET = 265

SERVER_INFO = struct.Struct("<256s4s4sQHB4s")  # 279 bytes, protocol 3.0 and later
SERVER_INFO_OLD = struct.Struct("<256s4s4s")  # 264 bytes, before 3.0
ECHO_REQUEST = struct.Struct("<Q")  # the client's token
ECHO_RESPONSE = struct.Struct("<QQ")  # the token echoed, the server's clock tick when the request arrived
_F32 = struct.Struct("<f")


class DatasetType(IntEnum):
    MARKERSET = 0
    RIGID_BODY = 1
    SKELETON = 2
    FORCE_PLATE = 3
    DEVICE = 4
    CAMERA = 5
    ASSET = 6


def parse_version(text: str) -> tuple[int, int]:
    """``"4.1"`` -> ``(4, 1)``; ``ValueError`` unless it is one of :data:`VERSIONS`."""
    major, sep, minor = text.strip().partition(".")
    if sep and major.isdigit() and minor.isdigit() and (int(major), int(minor)) in VERSIONS:
        return int(major), int(minor)
    known = ", ".join(f"{a}.{b}" for a, b in VERSIONS)
    raise ValueError(f"{text!r} is not a supported NatNet protocol version ({known})")


# -- messages ----------------------------------------------------------------------------------------------
def encode_request(text: str) -> bytes:
    """A NAT_REQUEST carrying a command string (``"FrameRate"``, ``"Bitstream,4.1"`` ...)."""
    return encode_message(MessageId.REQUEST, zstr(text))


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
    parts = [I32.pack(len(markersets))]
    for name, labels in markersets:
        body = b"".join([zstr(name), I32.pack(len(labels))] + [zstr(x) for x in labels])
        parts.append(I32X2.pack(DatasetType.MARKERSET, len(body)) if lists_sized(version)
                     else I32.pack(DatasetType.MARKERSET))
        parts.append(body)
    return encode_message(MessageId.MODELDEF, b"".join(parts))


def _count(p: bytes, pos: int, end: int, item: int, what: str) -> tuple[int, int]:
    """An i32 count of ``item``-byte (at least) records that must fit before ``end``; offset after it."""
    (n,) = I32.unpack_from(p, pos)
    pos += 4
    if n < 0 or n * item > end - pos:
        raise protocol_error(f"{what} {n} does not fit in the {end - pos} bytes left", pos)
    return n, pos


def _skip_rigid_body_description(p: bytes, pos: int, end: int, version: tuple[int, int]) -> int:
    _, pos = read_cstr(p, pos, end)  # name, then i32 id, i32 parent, 3f offset
    n, pos = _count(p, pos + 20, end, 16, "rigid body marker count")
    pos += 16 * n  # n x 3f positions, n x i32 active labels
    for _ in range(n if version[0] >= 4 else 0):
        _, pos = read_cstr(p, pos, end)  # marker names (4.0 and later)
    return pos


def _markerset_description(p: bytes, pos: int, end: int) -> tuple[str, tuple[str, ...], int]:
    name, pos = read_cstr(p, pos, end)
    n, pos = _count(p, pos, end, 1, f"marker count of {name!r}")
    labels = []
    for _ in range(n):
        label, pos = read_cstr(p, pos, end)
        labels.append(label)
    if len(set(labels)) != n:
        raise protocol_error(f"marker set {name!r} lists a marker name twice", pos)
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
        (kind,) = I32.unpack_from(p, pos)
        pos += 4
        if lists_sized(version):
            size, pos = _count(p, pos, n, 1, f"dataset {i + 1} byte size")
            if kind == DatasetType.MARKERSET:
                name, labels, used = _markerset_description(p, pos, pos + size)
                if used != pos + size:
                    raise protocol_error(f"marker set {name!r} says {size} bytes, uses {used - pos}", pos)
                sets[name] = labels
            pos += size
        elif kind == DatasetType.MARKERSET:
            name, labels, pos = _markerset_description(p, pos, n)
            sets[name] = labels
        elif kind == DatasetType.RIGID_BODY:
            pos = _skip_rigid_body_description(p, pos, n, version)
        elif kind == DatasetType.SKELETON:
            _, pos = read_cstr(p, pos, n)
            bodies, pos = _count(p, pos + 4, n, 24, "skeleton rigid body count")
            for _ in range(bodies):
                pos = _skip_rigid_body_description(p, pos, n, version)
        elif kind == DatasetType.CAMERA:
            _, pos = read_cstr(p, pos, n)
            pos += 28  # 3f position, 4f orientation
        else:
            return ModelDef(sets, unread=kind)
        if pos > n:
            raise protocol_error(f"dataset {i + 1} runs past the end", pos)
    if pos != n:
        raise protocol_error(f"{n - pos} bytes follow the last of {count} datasets", pos)
    return ModelDef(sets)


# -- requests and responses --------------------------------------------------------------------------------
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


def encode_response_int(value: int) -> bytes:
    """A NAT_RESPONSE carrying one int32 (Motive answers ``Bitstream,X.Y`` with 0 on success, -1 if not)."""
    return encode_message(MessageId.RESPONSE, I32.pack(value))


# -- echo --------------------------------------------------------------------------------------------------
def encode_echo_request(token: int) -> bytes:
    """NAT_ECHOREQUEST carrying ``token`` (a u64 the server sends back unchanged)."""
    return encode_message(MessageId.ECHO_REQUEST, ECHO_REQUEST.pack(token))


def decode_echo_request(payload: bytes) -> int:
    """The token of a NAT_ECHOREQUEST payload, which must be 8 bytes."""
    if len(payload) != ECHO_REQUEST.size:
        raise NatNetProtocolError(f"echo request has {len(payload)} bytes, expected {ECHO_REQUEST.size}")
    (token,) = ECHO_REQUEST.unpack(payload)
    return int(token)


def encode_echo_response(token: int, ticks: int) -> bytes:
    """NAT_ECHORESPONSE: ``token`` from the request, ``ticks`` of the server's clock when it arrived."""
    return encode_message(MessageId.ECHO_RESPONSE, ECHO_RESPONSE.pack(token, ticks))


def decode_echo_response(payload: bytes) -> tuple[int, int]:
    """``(token, server ticks)`` of a NAT_ECHORESPONSE payload, which must be 16 bytes."""
    if len(payload) != ECHO_RESPONSE.size:
        raise NatNetProtocolError(f"echo response has {len(payload)} bytes, expected {ECHO_RESPONSE.size}")
    token, ticks = ECHO_RESPONSE.unpack(payload)
    return int(token), int(ticks)
