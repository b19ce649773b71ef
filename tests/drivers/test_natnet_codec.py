"""NatNet codec: hand-built bytes per docs/protocol-natnet.md, round trips at 3.0/3.1/4.0/4.1, malformed
datagrams, and fuzzing of every decoder (random and mutated bytes: only NatNetProtocolError escapes) and of
the driver's datagram handling (every rejected datagram is counted)."""

from __future__ import annotations

import contextlib
import socket
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from visemespace.drivers.natnet.driver import NatNetDriver
from visemespace.drivers.natnet.frames import (
    LABELED_DTYPE,
    RIGID_BODY_DTYPE,
    FrameParams,
    MarkerParams,
    encode_frame,
    labeled_markers,
    markerset_xyz,
    parse_frame,
)
from visemespace.drivers.natnet.messages import (
    VERSIONS,
    ServerInfo,
    decode_connect,
    decode_echo_request,
    decode_echo_response,
    decode_frame_rate,
    decode_modeldef,
    decode_server_info,
    encode_connect,
    encode_echo_request,
    encode_echo_response,
    encode_frame_rate,
    encode_modeldef,
    encode_request,
    encode_response_int,
    encode_server_info,
    parse_version,
)
from visemespace.drivers.natnet.wire import (
    MessageId,
    NatNetProtocolError,
    decode_message,
    encode_message,
)
from visemespace.drivers.urls import SourceURL

V31, V41 = (3, 1), (4, 1)


def _s(text: str) -> bytes:
    return text.encode() + b"\0"


# -- hand-built bytes --------------------------------------------------------------------------------------
def test_message_header_and_requests():
    assert encode_message(MessageId.KEEPALIVE) == b"\x0a\x00\x00\x00"
    assert encode_request("FrameRate") == b"\x02\x00\x0a\x00FrameRate\x00"
    assert encode_connect(None) == b"\x00\x00\x05\x00Ping\x00"
    assert decode_message(b"\x07\x00\x02\x00ab") == (7, b"ab")
    assert encode_frame_rate(120.0) == b"\x03\x00\x04\x00" + struct.pack("<f", 120.0)
    assert decode_frame_rate(struct.pack("<f", 120.0)) == 120.0


def test_echo_request_and_response_bytes():
    """NAT_ECHOREQUEST: id 12, 8 bytes, the u64 token; NAT_ECHORESPONSE: id 13, 16 bytes, the token and the
    server's u64 clock tick, all little-endian (written out byte by byte here)."""
    token = 0x0102030405060708
    assert encode_echo_request(token) == b"\x0c\x00\x08\x00" + bytes([8, 7, 6, 5, 4, 3, 2, 1])
    assert decode_echo_request(bytes([8, 7, 6, 5, 4, 3, 2, 1])) == token
    response = encode_echo_response(token, 2**64 - 1)
    assert response == b"\x0d\x00\x10\x00" + bytes([8, 7, 6, 5, 4, 3, 2, 1]) + b"\xff" * 8
    assert decode_echo_response(response[4:]) == (token, 2**64 - 1)
    for bad in (b"", bytes(7), bytes(9)):
        with pytest.raises(NatNetProtocolError, match="echo request has"):
            decode_echo_request(bad)
    for bad in (b"", bytes(8), bytes(15), bytes(17)):
        with pytest.raises(NatNetProtocolError, match="echo response has"):
            decode_echo_response(bad)


def test_connect_block_carries_the_version_at_265():
    datagram = encode_connect((4, 1))
    assert datagram[:4] == b"\x00\x00\x0e\x01"  # id 0, 270 bytes
    payload = datagram[4:]
    assert len(payload) == 270 and payload[:5] == b"Ping\0" and payload[265:269] == b"\x04\x01\x00\x00"
    assert payload[269] == 0
    assert decode_connect(payload) == (4, 1)
    assert decode_connect(payload[:269]) == (4, 1)  # libNatNet's 269-byte form
    assert decode_connect(b"Ping\0") is None
    assert decode_connect(bytes(270)) is None


def test_server_info_bytes():
    payload = (
        b"Motive".ljust(256, b"\0") + bytes((3, 1, 0, 0)) + bytes((4, 1, 0, 0))
        + struct.pack("<Q", 10_000_000) + struct.pack("<H", 1511) + b"\x00" + bytes((239, 255, 42, 99))
    )
    assert len(payload) == 279
    info = decode_server_info(payload)
    assert info == ServerInfo("Motive", (3, 1, 0, 0), (4, 1, 0, 0), 10_000_000, 1511, False, "239.255.42.99")
    assert info.version == (4, 1)
    assert encode_server_info(info) == encode_message(MessageId.SERVERINFO, payload)
    old = decode_server_info(payload[:264].replace(bytes((4, 1, 0, 0)), bytes((2, 9, 0, 0))))
    assert old.data_port is None and old.version == (2, 9)
    with pytest.raises(NatNetProtocolError, match="279"):
        decode_server_info(payload[:270])


def test_modeldef_bytes_at_31_and_41_with_other_datasets():
    ms = _s("face") + struct.pack("<i", 2) + _s("lip-1") + _s("lip-2")
    rb = _s("head") + struct.pack("<ii3f", 1, -1, 0, 0, 0) + struct.pack("<i", 1) + struct.pack("<3f", 1, 2, 3)
    rb += struct.pack("<i", 0)  # active label of its one marker
    camera = _s("cam") + struct.pack("<7f", 0, 0, 0, 0, 0, 0, 1)
    v31 = struct.pack("<i", 3) + struct.pack("<i", 1) + rb + struct.pack("<i", 0) + ms + struct.pack("<i", 5) + camera
    assert decode_modeldef(v31, V31).markersets == {"face": ("lip-1", "lip-2")}
    rb4 = rb + _s("head-m1")  # 4.x: marker names
    v41 = struct.pack("<i", 2) + struct.pack("<ii", 1, len(rb4)) + rb4 + struct.pack("<ii", 0, len(ms)) + ms
    model = decode_modeldef(v41, V41)
    assert model.markersets == {"face": ("lip-1", "lip-2")} and model.unread is None
    assert encode_modeldef([("face", ("lip-1", "lip-2"))], V41) == encode_message(
        MessageId.MODELDEF, struct.pack("<iii", 1, 0, len(ms)) + ms
    )
    # a force plate description cannot be skipped before 4.1: the marker sets read so far are kept
    stopped = decode_modeldef(struct.pack("<i", 2) + struct.pack("<i", 0) + ms + struct.pack("<i", 3), V31)
    assert stopped.markersets == {"face": ("lip-1", "lip-2")} and stopped.unread == 3


def _hand_frame(version: tuple[int, int]) -> tuple[bytes, np.ndarray]:
    """A FRAMEOFDATA built field by field, with one of everything."""
    sized = version >= (4, 1)
    xyz = np.array([[0.1, 0.2, 0.3], [np.nan, np.nan, np.nan]], dtype="<f4")

    def lst(count: int, body: bytes) -> bytes:
        return struct.pack("<ii", count, len(body)) + body if sized else struct.pack("<i", count) + body

    rb = struct.pack("<i3f4ffh", 3, 1, 2, 3, 0, 0, 0, 1, 0.001, 1)
    parts = [
        struct.pack("<i", 4242),
        lst(2, _s("face") + struct.pack("<i", 2) + xyz.tobytes() + _s("all") + struct.pack("<i", 0)),
        lst(1, struct.pack("<3f", 9, 9, 9)),
        lst(1, rb),
        lst(1, struct.pack("<ii", 7, 2) + rb + rb),
    ]
    if sized:
        parts.append(lst(1, struct.pack("<iii", 1, 0, 0)))  # an asset: skipped by its size
    parts.append(lst(2, struct.pack("<i3ffhf", 1 << 16 | 1, 0.1, 0.2, 0.3, 0.01, 0x0C, 0.0002)
                     + struct.pack("<i3ffhf", 1 << 16 | 2, 0, 0, 0, 0.01, 0x09, 0.0)))
    parts.append(lst(1, struct.pack("<ii", 5, 2) + struct.pack("<i2f", 2, 1.5, 2.5) + struct.pack("<i", 0)))
    parts.append(lst(1, struct.pack("<ii", 6, 1) + struct.pack("<if", 1, 3.5)))
    parts.append(struct.pack("<IId", 11, 2, 70.7) + struct.pack("<QQQ", 100, 120, 130))
    if version[0] >= 4:
        parts.append(struct.pack("<II", 1700000000, 1 << 31))
    parts.append(struct.pack("<h", 0x01) + b"\0\0\0\0")
    return b"".join(parts), xyz


@pytest.mark.parametrize("version", VERSIONS)
def test_hand_built_frame_decodes(version):
    payload, xyz = _hand_frame(version)
    frame = parse_frame(payload, version)
    assert frame.frame_number == 4242 and set(frame.markersets) == {"face", "all"}
    got = markerset_xyz(payload, *frame.markersets["face"])
    np.testing.assert_array_equal(got, xyz)
    assert frame.markersets["all"][1] == 0
    assert frame.labeled["id"].tolist() == [65537, 65538]
    assert frame.labeled["params"].tolist() == [0x0C, 0x09]
    assert (frame.timecode, frame.subframe, frame.timestamp) == (11, 2, 70.7)
    assert frame.stamps == (100, 120, 130) and frame.params == 1
    assert frame.precision == ((1700000000, 1 << 31) if version[0] >= 4 else None)
    assert parse_frame(payload[:-4], version).frame_number == 4242  # the end tag is optional


@pytest.mark.parametrize("version", VERSIONS)
def test_frame_round_trip_with_everything(version):
    rng = np.random.default_rng(1)
    xyz = rng.normal(size=(17, 3))
    xyz[[2, 9]] = np.nan
    rbs = np.zeros(2, RIGID_BODY_DTYPE)
    rbs["id"] = [1, 2]
    lab = labeled_markers(xyz)
    datagram = encode_frame(
        99, [("all", xyz[:3]), ("face", xyz)], version, labeled=lab, unlabeled=xyz[:2] * 0,
        rigid_bodies=rbs, skeletons=[(4, rbs)], force_plates=[(1, [np.arange(3.0), np.zeros(0)])],
        devices=[(2, [np.ones(4)])], timestamp=1.25, timecode=(5, 6), stamps=(1, 2, 3), precision=(7, 8), params=2,
    )
    message_id, payload = decode_message(datagram)
    assert message_id == MessageId.FRAMEOFDATA
    frame = parse_frame(payload, version)
    np.testing.assert_array_equal(markerset_xyz(payload, *frame.markersets["face"]), xyz.astype(np.float32))
    np.testing.assert_array_equal(frame.labeled, lab)
    assert (frame.labeled["params"][[2, 9]] & MarkerParams.OCCLUDED).all()
    assert not (frame.labeled["params"][[0, 1]] & MarkerParams.OCCLUDED).any()
    assert (frame.frame_number, frame.timestamp, frame.timecode, frame.subframe) == (99, 1.25, 5, 6)
    assert frame.stamps == (1, 2, 3) and frame.params == 2
    assert frame.precision == ((7, 8) if version[0] >= 4 else None)


def test_versions_differ_where_the_doc_says():
    xyz = np.zeros((4, 3))
    size = {v: len(encode_frame(1, [("f", xyz)], v)) for v in VERSIONS}
    assert size[(3, 1)] == size[(3, 0)]
    assert size[(4, 0)] - size[(3, 1)] == 8  # precision timestamp
    assert size[(4, 1)] - size[(4, 0)] == 7 * 4 + 8  # a byte size for each of the 7 lists + the asset list


def test_parse_version():
    assert parse_version("4.1") == (4, 1) and parse_version(" 3.0") == (3, 0)
    for bad in ("4.2", "2.9", "4", "x.y", ""):
        with pytest.raises(ValueError, match="NatNet protocol version"):
            parse_version(bad)


def test_int_response_and_frame_params_bits():
    assert decode_message(encode_response_int(-1)) == (MessageId.RESPONSE, struct.pack("<i", -1))
    assert (FrameParams.RECORDING, FrameParams.MODELS_CHANGED) == (0x01, 0x02)
    frame = parse_frame(decode_message(encode_frame(1, [], (4, 1), params=FrameParams.MODELS_CHANGED))[1], (4, 1))
    assert frame.params & FrameParams.MODELS_CHANGED and not frame.params & FrameParams.RECORDING


# -- malformed ---------------------------------------------------------------------------------------------
def _frame41() -> bytes:
    ones = np.ones((3, 3))
    return decode_message(encode_frame(1, [("face", ones)], V41, labeled=labeled_markers(ones)))[1]


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda p: p[:-7], "ends inside a field|follow"),
        (lambda p: p + b"\0", "follow the frame suffix"),
        (lambda p: p[:8] + struct.pack("<i", 9999) + p[12:], "byte size"),  # marker set list size
        (lambda p: p[:4] + struct.pack("<i", -1) + p[8:], "count"),
        (lambda p: p[:13] + b"X" * 4 + p[17:], "NUL|count|byte size"),  # name terminator gone
        (lambda p: b"", "ends inside a field"),
    ],
)
def test_malformed_frames_raise(mutate, match):
    with pytest.raises(NatNetProtocolError, match=match):
        parse_frame(mutate(_frame41()), V41)


def test_malformed_messages_raise():
    with pytest.raises(NatNetProtocolError, match="header"):
        decode_message(b"\x07\x00")
    with pytest.raises(NatNetProtocolError, match="says 3 payload bytes but carries 2"):
        decode_message(b"\x07\x00\x03\x00ab")
    with pytest.raises(NatNetProtocolError, match="twice"):
        decode_modeldef(decode_message(encode_modeldef([("f", ("a", "a"))], V41))[1], V41)
    with pytest.raises(NatNetProtocolError, match="positive"):
        decode_frame_rate(struct.pack("<f", float("nan")))
    with pytest.raises(ValueError, match="exceeds"):
        encode_message(MessageId.MODELDEF, bytes(70000))


# -- fuzzing -----------------------------------------------------------------------------------------------
def _apply(body: bytes, flips) -> bytes:
    out = bytearray(body)
    for i, v in flips:
        out[i] = v
    return bytes(out)


def _mutations(body: bytes):
    flip = st.tuples(st.integers(0, len(body) - 1), st.integers(0, 255))
    return st.one_of(
        st.binary(max_size=300),
        st.lists(flip, min_size=1, max_size=6).map(lambda fs: _apply(body, fs)),
        st.integers(0, len(body)).map(lambda n: body[:n]),
    )


_XYZ = np.arange(15.0).reshape(5, 3) / 10
_FRAMES = {v: decode_message(encode_frame(3, [("face", _XYZ)], v, labeled=labeled_markers(_XYZ),
                                          rigid_bodies=np.zeros(1, RIGID_BODY_DTYPE),
                                          force_plates=[(1, [np.ones(2)])]))[1] for v in VERSIONS}
_MODELDEFS = {v: decode_message(encode_modeldef([("face", tuple("abcde"))], v))[1] for v in VERSIONS}
_INFO = decode_message(encode_server_info(ServerInfo("Motive", (3, 1, 0, 0), (4, 1, 0, 0), 1, 1511)))[1]


@settings(max_examples=300, deadline=None)
@given(version=st.sampled_from(VERSIONS), data=st.data())
def test_fuzz_parse_frame_raises_only_protocol_errors(version, data):
    payload = data.draw(_mutations(_FRAMES[version]))
    try:
        frame = parse_frame(payload, version)
    except NatNetProtocolError:
        return
    for offset, count in frame.markersets.values():
        assert markerset_xyz(payload, offset, count).shape == (count, 3)
    assert frame.labeled.dtype == LABELED_DTYPE


@settings(deadline=None)  # the machine is shared: no per-example time limit
@given(version=st.sampled_from(VERSIONS), data=st.data())
def test_fuzz_modeldef_raises_only_protocol_errors(version, data):
    try:
        model = decode_modeldef(data.draw(_mutations(_MODELDEFS[version])), version)
    except NatNetProtocolError:
        return
    assert all(isinstance(v, tuple) for v in model.markersets.values())


@settings(deadline=None)  # the machine is shared: no per-example time limit
@given(payload=_mutations(_INFO))
def test_fuzz_server_info_connect_and_rate(payload):
    with contextlib.suppress(NatNetProtocolError):
        decode_server_info(payload)
    asked = decode_connect(payload)  # never raises
    assert asked is None or len(asked) == 2
    with contextlib.suppress(NatNetProtocolError):
        decode_frame_rate(payload[:4])


@settings(deadline=None)  # the machine is shared: no per-example time limit
@given(datagram=st.binary(max_size=80))
def test_fuzz_decode_message(datagram):
    try:
        message_id, payload = decode_message(datagram)
    except NatNetProtocolError:
        return
    assert len(payload) == len(datagram) - 4 and 0 <= message_id <= 0xFFFF


def _server_info(version: tuple[int, int]) -> ServerInfo:
    return ServerInfo("Motive", (3, 1, 0, 0), (*version, 0, 0), 10_000_000, 1511, False, "0.0.0.0")


@pytest.fixture(scope="module")
def fed_driver():
    """A driver in its streaming state without a server (``adopt_session``); its requests go to ``peer``."""
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.bind(("127.0.0.1", 0))
    peer.setblocking(False)
    driver = NatNetDriver(SourceURL.parse(f"natnet://127.0.0.1:{peer.getsockname()[1]}"))
    driver.adopt_session(_server_info(V41), _MODELDEFS[V41])
    yield driver, peer
    driver.close()
    peer.close()


@settings(suppress_health_check=[HealthCheck.function_scoped_fixture], max_examples=300, deadline=None)
@given(
    version=st.sampled_from(VERSIONS),
    message_id=st.sampled_from([7, 7, 7, 5, 3, 1, 8, 13, 100, 9, 42]),
    port=st.sampled_from([1511, 1511, 1510]),
    sized_ok=st.booleans(),
    data=st.data(),
)
def test_fuzz_driver_counts_every_rejected_datagram(fed_driver, version, message_id, port, sized_ok, data):
    driver, peer = fed_driver
    driver.adopt_session(_server_info(version), _MODELDEFS[version])
    assert driver.version == version and driver.labels == tuple("abcde") and driver.markerset == "face"
    source = _MODELDEFS[version] if message_id == 5 else _FRAMES[version]
    payload = data.draw(_mutations(source))
    size = len(payload) if sized_ok else data.draw(st.integers(0, 0xFFFF))
    datagram = struct.pack("<HH", message_id, size) + payload
    before = (driver.stats.bad_packets, driver.stats.dropped)
    frame = driver.feed_datagram(datagram, ("127.0.0.1", port))  # must not raise
    bad = driver.stats.bad_packets - before[0]
    dropped = driver.stats.dropped - before[1]
    header_ok = size == len(payload)
    if not header_ok or (message_id == 7 and port != 1511) or message_id in (9, 42, 13):
        assert (frame, bad, dropped) == (None, 1, 0)  # 13: no echo request was sent, so no response is right
    elif message_id == 7:
        assert (frame is not None) + bad + dropped == 1, "a frame is delivered, bad or dropped"
        if frame is not None:
            assert frame.positions.shape == (5, 3)
            assert (frame.valid == np.isfinite(frame.positions).all(axis=1)).all()
    elif message_id == 5:
        assert frame is None and bad in (0, 1)
        if not bad:  # the only marker set of the (perhaps mutated) definition was adopted
            assert isinstance(driver.markerset, str) and len(set(driver.labels)) == len(driver.labels)
    elif message_id == 1:  # a SERVERINFO during the session must decode (a frame's bytes hardly ever do)
        assert frame is None and bad in (0, 1)
    else:
        assert (frame, bad) == (None, 0)
    try:
        while peer.recv(65536):  # drain the model requests the driver sent
            pass
    except BlockingIOError:
        pass


def test_driver_rejects_other_hosts(fed_driver):
    driver, _ = fed_driver
    driver.adopt_session(_server_info(V41), _MODELDEFS[V41])
    before = driver.stats.bad_packets
    datagram = encode_message(MessageId.FRAMEOFDATA, _FRAMES[V41])
    assert driver.feed_datagram(datagram, ("10.9.9.9", 1511)) is None
    assert driver.stats.bad_packets == before + 1
    frame = driver.feed_datagram(datagram, ("127.0.0.1", 1511))
    assert frame is not None and frame.seq == 3
    np.testing.assert_array_equal(frame.positions, _XYZ.astype(np.float32).astype(np.float64) * 1000.0)


def test_adopt_session_refuses_what_a_handshake_refuses():
    d = NatNetDriver(SourceURL.parse("natnet://127.0.0.1:9?subject=face&data_port=1511"))
    with pytest.raises(ConnectionError, match="server streams NatNet 4.2"):
        d.adopt_session(_server_info((4, 2)), _MODELDEFS[V41])
    with pytest.raises(ConnectionError, match="no marker set 'face'"):
        d.adopt_session(_server_info(V41), decode_message(encode_modeldef([("body", ("x",))], V41))[1])
    assert not d.connected
    d.adopt_session(_server_info(V41), _MODELDEFS[V41])
    assert d.connected and (d.version, d.data_port, d.markerset, d.labels) == (V41, 1511, "face", tuple("abcde"))
    d.close()
    assert not d.connected
