"""Vicon CGStream codec: layouts from bytes built by hand, round trips, framing, client caching, fuzzing."""

from __future__ import annotations

import contextlib
import struct
import tracemalloc

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from visemespace.drivers.urls import SourceURL, SourceURLError
from visemespace.drivers.vicon.columns import DENSE_CELLS
from visemespace.drivers.vicon.driver import ViconDriver
from visemespace.drivers.vicon.objects import (
    TC_NTSC,
    TC_PAL,
    Segment,
    SubjectInfo,
    Timecode,
    decode_application_info,
    decode_contents,
    decode_frame_rate_info,
    decode_labeled_recons,
    decode_latency_info,
    decode_object_enums,
    decode_object_quality,
    decode_ping,
    decode_request_frame,
    decode_stream_info,
    decode_subject_health,
    decode_subject_info,
    decode_timecode,
    decode_u32,
    decode_unlabeled_recons,
    encode_contents,
    encode_frame_rate_info,
    encode_labeled_recons,
    encode_latency_info,
    encode_object_enums,
    encode_object_quality,
    encode_ping,
    encode_request_frame,
    encode_stream_info,
    encode_subject_info,
    encode_timecode,
    encode_u32,
    encode_unlabeled_recons,
    frame_period,
    labeled_records,
    rate_of,
)
from visemespace.drivers.vicon.stream import ViconStream
from visemespace.drivers.vicon.wire import (
    CONTENTS,
    FRAME_INFO,
    LABELED_RECON,
    LABELED_RECONS,
    OBJECT_ENUMS,
    OBJECT_QUALITY,
    PACKET_ID,
    PING,
    STREAM_INFO,
    SUBJECT_INFO,
    UNLABELED_RECON,
    CodecError,
    FramingError,
    PacketReader,
    encode_packet,
    split_objects,
)


def packet_body(objects: list[tuple[int, bytes]]) -> bytes:
    return encode_packet(objects)[8:]


def subject(sid: int, name: str, markers: list[str]) -> bytes:
    ids = tuple(enumerate(markers, start=1))
    return encode_subject_info(SubjectInfo(sid, name, ids, (Segment(0, 1, name),), ((1, 1),)))


def recons(rows: list[tuple[int, int, tuple[float, float, float]]]) -> bytes:
    rec = labeled_records(
        np.array([r[0] for r in rows]), np.array([r[1] for r in rows]), np.array([r[2] for r in rows])
    )
    return encode_labeled_recons(rec)


# -- layouts from bytes built by hand -----------------------------------------------------------------
def test_labeled_recon_is_116_bytes_in_doc_order() -> None:
    assert LABELED_RECON.itemsize == 116
    cov = [float(i) for i in range(9)]
    one = struct.pack("<IId3d9dI", 7, 3, 6.5, 1.25, -2.5, 1e3, *cov, 42)
    assert len(one) == 116
    rec = decode_labeled_recons(struct.pack("<I", 2) + one + one)
    assert rec.shape == (2,)
    assert rec["subject"][1] == 7 and rec["marker"][1] == 3 and rec["trajectory"][0] == 42
    assert rec["radius"][0] == 6.5
    np.testing.assert_array_equal(rec["pos"][0], [1.25, -2.5, 1e3])
    np.testing.assert_array_equal(rec["cov"][0], cov)


def test_unlabeled_recon_is_108_bytes() -> None:
    one = struct.pack("<d3d9dI", 4.0, 1.0, 2.0, 3.0, *([0.0] * 9), 9)
    assert len(one) == 108 == UNLABELED_RECON.itemsize
    rec = decode_unlabeled_recons(struct.pack("<I", 1) + one)
    np.testing.assert_array_equal(rec["pos"], [[1.0, 2.0, 3.0]])
    assert rec["trajectory"][0] == 9


def test_subject_info_from_hand_built_bytes() -> None:
    def s(text: str) -> bytes:
        return struct.pack("<I", len(text)) + text.encode()

    raw = (
        struct.pack("<I", 5) + s("Face")
        + struct.pack("<I", 1) + struct.pack("<II6f", 0, 1, 0, 0, 0, 1, 1, 1) + s("Head")
        + struct.pack("<I", 2) + struct.pack("<I", 1) + s("LipU") + struct.pack("<I", 2) + s("LipD")
        + struct.pack("<I", 1) + struct.pack("<II", 1, 1)
    )  # fmt: skip
    info = decode_subject_info(raw)
    assert info == SubjectInfo(5, "Face", ((1, "LipU"), (2, "LipD")),
                                  (Segment(0, 1, "Head", (0, 0, 0, 1, 1, 1)),), ((1, 1),))  # fmt: skip
    assert encode_subject_info(info) == raw


def test_timecode_wire_order_is_17_bytes() -> None:
    raw = bytes([10, 20, 30, 12]) + struct.pack("<HHIIB", 1, 2, TC_NTSC, 0xDEADBEEF, 1)
    assert len(raw) == 17
    tc = decode_timecode(raw)
    assert (tc.hours, tc.minutes, tc.seconds, tc.frames, tc.subframe, tc.subframes_per_frame) == (
        10,
        20,
        30,
        12,
        1,
        2,
    )
    assert tc.standard == TC_NTSC and tc.user_bits == 0xDEADBEEF and tc.field == 1
    assert encode_timecode(tc) == raw


def test_small_objects_from_bytes() -> None:
    assert decode_object_enums(struct.pack("<4I", 3, 1, 6, 100004)) == {1, 6, 100004}
    assert decode_request_frame(b"\x01") is True and decode_request_frame(b"\x00") is False
    assert decode_u32(struct.pack("<I", 123)) == 123
    assert decode_ping(struct.pack("<Q", 2**63 + 5)) == 2**63 + 5
    assert decode_stream_info(struct.pack("<q", 1_350_000)) == 1_350_000
    assert decode_application_info(b"\x01") == 1
    contents = decode_contents(struct.pack("<5I", 2, 5, 1, 6, 1) + struct.pack("<3I", 2, 1, 2))
    assert contents.table == {5: 1, 6: 1} and contents.unchanged == {1, 2}
    lat = struct.pack("<I", 1) + struct.pack("<I", 3) + b"Net" + struct.pack("<d", 0.5)
    assert decode_latency_info(lat) == (("Net", 0.5),)
    assert decode_object_quality(struct.pack("<Id", 2, 0.75)) == (2, 0.75)
    assert decode_subject_health(struct.pack("<Idd", 2, 1.5, 0.9)) == (2, 1.5, 0.9)


def test_round_trips() -> None:
    assert decode_object_enums(encode_object_enums([7, 1, 7, 100004])) == {1, 7, 100004}
    assert decode_request_frame(encode_request_frame(True)) is True
    assert decode_ping(encode_ping(2**64 - 1)) == 2**64 - 1
    c = decode_contents(encode_contents({6: 1, 2: 3}, {1, 37}))
    assert c.table == {2: 3, 6: 1} and c.unchanged == {1, 37}
    assert decode_latency_info(encode_latency_info([("a", 1.0), ("bé", 2.5)])) == (
        ("a", 1.0),
        ("bé", 2.5),
    )
    assert decode_frame_rate_info(encode_frame_rate_info({"Camera": 100.0})) == {"Camera": 100.0}
    tc = Timecode(1, 2, 3, 4, 1, 2, TC_PAL, 7, 0)
    assert decode_timecode(encode_timecode(tc)) == tc
    pos = np.array([[1.0 / 3, -2e-300, 5e300], [np.pi, 0.0, -0.0]])
    rec = decode_labeled_recons(encode_labeled_recons(labeled_records([1, 2], [3, 4], pos, 7.0)))
    assert rec["pos"].tobytes() == pos.tobytes()  # f64 exact
    assert (
        list(rec["subject"]) == [1, 2] and list(rec["marker"]) == [3, 4] and list(rec["radius"]) == [7.0, 7.0]
    )
    unl = np.zeros(3, UNLABELED_RECON)
    unl["pos"] = np.arange(9.0).reshape(3, 3)
    np.testing.assert_array_equal(
        decode_unlabeled_recons(encode_unlabeled_recons(unl))["pos"], unl["pos"]
    )
    assert frame_period(100.0) == 1_350_000 and rate_of(1_350_000) == 100.0 and rate_of(0) == 0.0


def test_trailing_bytes_are_ignored_but_short_payloads_rejected() -> None:
    assert decode_u32(struct.pack("<II", 9, 99)) == 9
    for decode, payload in [
        (decode_u32, b"\x01\x02"),
        (decode_ping, b"\x00" * 7),
        (decode_timecode, b"\x00" * 16),
        (decode_labeled_recons, struct.pack("<I", 2) + b"\x00" * 200),
        (decode_subject_info, struct.pack("<II", 1, 50) + b"abc"),
        (decode_object_enums, struct.pack("<I", 1_000_000)),
    ]:
        with pytest.raises(CodecError):
            decode(payload)


def test_split_objects_rejects_overrun() -> None:
    body = packet_body([(FRAME_INFO, encode_u32(1)), (999, b"xyz")])
    assert [(e, bytes(p)) for e, p in split_objects(body)] == [(5, struct.pack("<I", 1)), (999, b"xyz")]
    with pytest.raises(CodecError):
        split_objects(body[:-1])
    with pytest.raises(CodecError):
        split_objects(body + b"\x00\x00")


# -- framing -------------------------------------------------------------------------------------------
def test_packet_reader_byte_by_byte_and_batched() -> None:
    pkts = [encode_packet([(FRAME_INFO, encode_u32(i))]) for i in range(5)]
    stream = b"".join(pkts)
    reader = PacketReader()
    got = [body for i in range(len(stream)) for body in reader.data_received(stream[i : i + 1])]
    assert got == [p[8:] for p in pkts] and reader.buffered == 0
    it = reader.data_received(stream)
    assert next(it) == pkts[0][8:]  # stop early: the rest stays buffered
    assert list(reader.iter_packets()) == [p[8:] for p in pkts[1:]]


def test_packet_reader_loses_framing_loudly() -> None:
    with pytest.raises(FramingError):
        list(PacketReader().data_received(struct.pack("<II", 0x12345678, 0)))
    with pytest.raises(FramingError):
        list(PacketReader(max_packet=100).data_received(struct.pack("<II", PACKET_ID, 101)))


# -- the client's caching rules (section 7) ------------------------------------------------------------
STATICS = [(STREAM_INFO, encode_stream_info(1_350_000)), (SUBJECT_INFO, subject(1, "S", ["a", "b"]))]


def frame(i: int) -> list[tuple[int, bytes]]:
    return [(FRAME_INFO, encode_u32(i)), (LABELED_RECONS, recons([(1, 1, (1.0, 2.0, float(i)))]))]


def test_caching_object_quality_without_unchanged_forgets_subjects() -> None:
    s = ViconStream(None)
    f0 = s.handle(packet_body(STATICS + frame(0)), 0.0).frame
    assert f0 is not None and f0.labels == ("a", "b") and list(f0.valid) == [True, False]
    f1 = s.handle(packet_body(frame(1)), 0.0).frame  # dynamic only: statics kept, the same labels object
    assert f1 is not None and f1.labels is f0.labels and f1.t_source == 0.01
    quality = (OBJECT_QUALITY, encode_object_quality(1, 1.0))
    f2 = s.handle(packet_body([quality] + frame(2)), 0.0).frame
    assert f2 is not None and f2.labels == () and s.subjects == () and s.rate == 0.0


def test_caching_object_quality_with_unchanged_keeps_subjects() -> None:
    s = ViconStream(None)
    f0 = s.handle(packet_body(STATICS + frame(0)), 0.0).frame
    quality = (OBJECT_QUALITY, encode_object_quality(1, 1.0))
    contents = (CONTENTS, encode_contents({}, {STREAM_INFO, SUBJECT_INFO}))
    f1 = s.handle(packet_body([quality, contents] + frame(1)), 0.0).frame
    assert f0 is not None and f1 is not None and f1.labels is f0.labels and s.rate == 100.0
    np.testing.assert_array_equal(f1.positions[0], [1.0, 2.0, 1.0])


def test_unchanged_dynamic_objects_are_copied_and_statics_alone_make_no_frame() -> None:
    s = ViconStream(None)
    assert s.handle(packet_body(STATICS), 0.0).frame is None
    s.handle(packet_body(frame(0)), 0.0)
    contents = (CONTENTS, encode_contents({}, {LABELED_RECONS}))
    f = s.handle(packet_body([contents, (FRAME_INFO, encode_u32(9))]), 0.0).frame
    assert f is not None and f.seq == 9 and list(f.valid) == [True, False]


def test_several_subjects_and_subject_filter() -> None:
    statics = [(SUBJECT_INFO, subject(1, "A", ["m1", "m2"])), (SUBJECT_INFO, subject(9, "B", ["m1"]))]
    rows = [(9, 1, (7.0, 8.0, 9.0)), (1, 2, (4.0, 5.0, 6.0)), (1, 5, (0.0, 0.0, 0.0))]  # marker 5: no label
    dyn = [(FRAME_INFO, encode_u32(3)), (LABELED_RECONS, recons(rows))]
    f = ViconStream(None).handle(packet_body(statics + dyn), 0.0).frame
    assert f is not None and f.labels == ("A:m1", "A:m2", "B:m1") and f.t_source is None
    np.testing.assert_array_equal(f.positions, [[np.nan] * 3, [4.0, 5.0, 6.0], [7.0, 8.0, 9.0]])
    g = ViconStream("B").handle(packet_body(statics + dyn), 0.0).frame
    assert g is not None and g.labels == ("m1",) and list(g.positions[0]) == [7.0, 8.0, 9.0]
    assert ViconStream("C").handle(packet_body(statics + dyn), 0.0) == (None, True, (), None)


def test_huge_ids_use_the_sorted_lookup() -> None:
    statics = [
        (SUBJECT_INFO, encode_subject_info(SubjectInfo(4_000_000_000, "S", ((3_000_000, "x"),))))
    ]
    dyn = [
        (FRAME_INFO, encode_u32(0)),
        (LABELED_RECONS, recons([(4_000_000_000, 3_000_000, (1, 2, 3))])),
    ]
    s = ViconStream(None)
    f = s.handle(packet_body(statics + dyn), 0.0).frame  # a dense table would need 1.2e16 cells
    assert f is not None and list(f.positions[0]) == [1, 2, 3]


def test_ids_just_past_the_dense_limit_cost_no_table() -> None:
    """Ids whose (subject x marker) table would just exceed DENSE_CELLS (8 MB of intp) are looked up by the
    sorted search: handling the SubjectInfo allocates far less than that table, and the frame is right."""
    sid, mid = 1025, 1024  # (1025 + 1) * (1024 + 1) cells > 1 << 20
    assert (sid + 1) * (mid + 1) > DENSE_CELLS
    statics = [(SUBJECT_INFO, encode_subject_info(SubjectInfo(sid, "S", ((mid, "x"), (1, "y")))))]
    dyn = [
        (FRAME_INFO, encode_u32(0)),
        (LABELED_RECONS, recons([(sid, 1, (4, 5, 6)), (sid, mid, (1, 2, 3)), (sid, 7, (9, 9, 9))])),
    ]
    body = packet_body(statics + dyn)
    s = ViconStream(None)
    tracemalloc.start()
    try:
        f = s.handle(body, 0.0).frame
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert f is not None and f.labels == ("x", "y")
    np.testing.assert_array_equal(f.positions, [[1, 2, 3], [4, 5, 6]])  # marker 7 has no label: not placed
    assert peak < DENSE_CELLS * np.dtype(np.intp).itemsize // 8


def test_frame_without_frame_info_is_rejected_and_nothing_applied() -> None:
    s = ViconStream(None)
    s.handle(packet_body(STATICS + frame(0)), 0.0)
    with pytest.raises(CodecError):
        s.handle(packet_body([(SUBJECT_INFO, subject(1, "Z", ["q"]))] + frame(1)[1:]), 0.0)
    assert s.subjects == ("S",)


# -- URL -----------------------------------------------------------------------------------------------
def test_url_options_strict() -> None:
    d = ViconDriver(SourceURL.parse("vicon://10.0.0.2?subject=Face&mode=prefetch"))
    assert (d.host, d.port, d.subject, d.mode) == ("10.0.0.2", 801, "Face", "prefetch")
    assert ViconDriver(SourceURL.parse("vicon://h:9000")).mode == "push"
    for bad in [
        "vicon://h?mode=fast",
        "vicon://h?rate=1",
        "vicon://h/x",
        "vicon://?mode=push",
        "vicon://h?subject=",
    ]:
        with pytest.raises(SourceURLError):
            ViconDriver(SourceURL.parse(bad))


# -- fuzzing -------------------------------------------------------------------------------------------
DECODERS = [
    decode_object_enums, decode_request_frame, decode_u32, decode_ping, decode_contents,
    decode_stream_info, decode_application_info, decode_subject_info, decode_labeled_recons,
    decode_unlabeled_recons, decode_timecode, decode_latency_info, decode_frame_rate_info,
    decode_object_quality, decode_subject_health, split_objects,
]  # fmt: skip
FUZZ = settings(max_examples=300, deadline=500, suppress_health_check=[HealthCheck.too_slow])


@FUZZ
@given(st.binary(max_size=300))
def test_fuzz_decoders_raise_only_codec_error(data: bytes) -> None:
    for decode in DECODERS:
        with contextlib.suppress(CodecError):
            decode(data)


@FUZZ
@given(st.lists(st.binary(max_size=64), max_size=20))
def test_fuzz_packet_reader(chunks: list[bytes]) -> None:
    reader = PacketReader(max_packet=4096)
    try:
        for chunk in chunks:
            for body in reader.data_received(chunk):
                assert len(body) <= 4096
    except FramingError:
        return
    assert reader.buffered <= 4096 + 8 + 64


GOOD = encode_packet(
    STATICS + frame(5) + [(CONTENTS, encode_contents({5: 1}, ())), (PING, b"\0" * 8)]
)

ENUMS_BODY = encode_packet([(OBJECT_ENUMS, encode_object_enums([1, 2, 5, 6, 7, 100004]))])[8:]


def fresh_driver() -> ViconDriver:
    d = ViconDriver(SourceURL.parse("vicon://127.0.0.1:1"))
    d.handle_packet(ENUMS_BODY)  # past the handshake; no socket, so nothing is sent
    return d


@FUZZ
@given(st.data())
def test_fuzz_mutated_packets_are_counted_never_fatal(data: st.DataObject) -> None:
    d = fresh_driver()
    raw = bytearray(GOOD)
    for _ in range(data.draw(st.integers(1, 6))):
        i = data.draw(st.integers(8, len(raw) - 1))
        raw[i] = data.draw(st.integers(0, 255))
    if data.draw(st.booleans()):
        raw = raw[: data.draw(st.integers(8, len(raw)))]
    body = bytes(raw[8:])
    before = d.stats.bad_packets
    frame = d.handle_packet(body)
    try:
        split_objects(body)
        ViconStream(None).handle(body, 0.0)
        ok = True
    except CodecError:
        ok = False
    assert d.stats.bad_packets == before + (0 if ok else 1)
    if frame is not None:
        assert frame.positions.shape == (len(frame.labels), 3)
        np.testing.assert_array_equal(frame.valid, np.isfinite(frame.positions).all(axis=1))
