"""The Vicon fast paths give exactly what the general code gives: frames and client state of
``ViconStream.handle`` (fast path first) against ``ViconStream.handle_full`` on the same packet sequences
(hand-built, simulator-made and hypothesis-generated, mutated ones included), and the simulator's
pre-encoded packets against the generic ``drivers.vicon.objects`` encoders."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from visemespace.drivers.frame import MarkerFrame
from visemespace.drivers.recordings import Recording
from visemespace.drivers.vicon.objects import (
    Segment,
    SubjectInfo,
    decode_latency_info,
    encode_application_info,
    encode_contents,
    encode_labeled_recons,
    encode_latency_info,
    encode_object_enums,
    encode_object_quality,
    encode_ping,
    encode_stream_info,
    encode_subject_info,
    encode_timecode,
    encode_u32,
    encode_unlabeled_recons,
    labeled_records,
)
from visemespace.drivers.vicon.stream import Update, ViconStream
from visemespace.drivers.vicon.wire import (
    APPLICATION_INFO,
    CONTENTS,
    FRAME_INFO,
    HARDWARE_FRAME_INFO,
    LABELED_RECON,
    LABELED_RECONS,
    LATENCY_INFO,
    LOCAL_SEGMENTS,
    NO_FRAME,
    OBJECT_ENUMS,
    OBJECT_QUALITY,
    PING,
    STREAM_INFO,
    SUBJECT_INFO,
    TIMECODE,
    UNLABELED_RECON,
    UNLABELED_RECONS,
    CodecError,
    encode_packet,
    split_objects,
)
from visemespace.simulators.vicon.server import ViconSimulator, timecode_for


def body_of(objects: list[tuple[int, bytes]]) -> bytes:
    return encode_packet(objects)[8:]


def subject_info(sid: int, name: str, markers: list[tuple[int, str]]) -> bytes:
    return encode_subject_info(SubjectInfo(sid, name, tuple(markers), (Segment(0, 1, name),)))


def recons(rows: list[tuple[int, int, tuple[float, float, float]]]) -> bytes:
    rec = np.zeros(len(rows), LABELED_RECON)
    for i, (s, m, p) in enumerate(rows):
        rec[i]["subject"], rec[i]["marker"], rec[i]["pos"] = s, m, p
    return encode_labeled_recons(rec)


def _norm(value: object) -> object:
    if isinstance(value, np.ndarray):
        return (value.dtype.str, value.shape, value.tobytes())
    if isinstance(value, dict):
        return {k: _norm(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_norm(v) for v in value]
    return value


def state(s: ViconStream) -> dict[str, object]:
    """Everything a caller can see of a stream, in comparable form."""
    return {
        "static": _norm(s.static), "dynamic": _norm(s.dynamic), "labels": s.labels, "subjects": s.subjects,
        "rate": s.rate, "period": s.frame_period, "axis": s.axis_up,
        "unlabelled": _norm(s.unlabelled), "timecode": s.timecode, "latency": s.latency_samples,
    }  # fmt: skip


def assert_same_frame(a: MarkerFrame | None, b: MarkerFrame | None) -> None:
    if a is None or b is None:
        assert a is None and b is None
        return
    assert (a.seq, a.t_source, a.t_recv, a.labels) == (b.seq, b.t_source, b.t_recv, b.labels)
    assert a.positions.dtype == b.positions.dtype == np.float64 and a.positions.shape == b.positions.shape
    np.testing.assert_array_equal(a.positions, b.positions)
    assert a.valid.dtype == b.valid.dtype == bool
    np.testing.assert_array_equal(a.valid, b.valid)


def run_both(bodies: list[bytes], subject: str | None = None) -> ViconStream:
    """Feed ``bodies`` to a fast and a full-path stream, comparing after every packet; return the fast one."""
    fast, full = ViconStream(subject), ViconStream(subject)
    previous: list[MarkerFrame] = []
    for i, body in enumerate(bodies):
        try:
            got: Update | Exception = fast.handle(body, float(i))
        except CodecError as exc:
            got = exc
        try:
            want: Update | Exception = full.handle_full(body, float(i))
        except CodecError as exc:
            want = exc
        assert isinstance(got, Exception) == isinstance(want, Exception), (i, got, want)
        if not isinstance(got, Exception) and not isinstance(want, Exception):
            assert_same_frame(got.frame, want.frame)
            assert got[1:] == want[1:], i  # dropped, pings, enums
            if got.frame is not None:  # fresh buffers: queued frames never change under the consumer
                f = got.frame
                assert f.positions.flags.writeable and f.valid.flags.writeable
                assert not any(np.shares_memory(f.positions, p.positions) for p in previous)
                previous.append(f)
        assert state(fast) == state(full), i
    return fast


# -- hand-built and simulator-made streams ------------------------------------------------------------
STATICS = [
    (STREAM_INFO, encode_stream_info(1_350_000)),
    (SUBJECT_INFO, subject_info(1, "S", [(1, "a"), (2, "b"), (3, "c")])),
]


def dyn(i: int, rows: list[tuple[int, int, tuple[float, float, float]]]) -> list[tuple[int, bytes]]:
    return [
        (FRAME_INFO, encode_u32(i)),
        (TIMECODE, encode_timecode(timecode_for(i, 100.0))),
        (LABELED_RECONS, recons(rows)),
        (UNLABELED_RECONS, encode_unlabeled_recons(np.zeros(i % 3, UNLABELED_RECON))),
        (LATENCY_INFO, encode_latency_info([("Net", 0.001 * i), ("Cam", 0.5)])),
    ]


def test_steady_frames_take_the_fast_path_with_occlusion_and_reordering() -> None:
    full = [(1, 1, (1.0, 2.0, 3.0)), (1, 2, (4.0, 5.0, 6.0)), (1, 3, (7.0, 8.0, 9.0))]
    patterns = [full, full[::-1], full[:1], [full[2], (1, 9, (0.0, 0.0, 0.0)), (7, 1, (1.0, 1.0, 1.0))],
                [(1, 2, (np.nan, 0.0, 0.0)), (1, 1, (np.inf, 1.0, 1.0))], [], full, [full[1], full[1]]]  # fmt: skip
    bodies = [body_of(STATICS + dyn(0, full))]
    bodies += [body_of(dyn(i, patterns[i % len(patterns)])) for i in range(1, 40)]
    bodies.insert(10, body_of(STATICS + dyn(100, full)))  # the statics again, byte-identical
    s = run_both(bodies)
    assert s.fast_packets == len(bodies) - 1  # only the first packet needed the full path


def test_lazily_kept_dynamics_feed_enums_unchanged() -> None:
    full = [(1, 1, (1.0, 2.0, 3.0)), (1, 3, (7.0, 8.0, 9.0))]
    contents = (CONTENTS, encode_contents({}, {LABELED_RECONS, TIMECODE}))
    bodies = [body_of(STATICS + dyn(0, full)), body_of(dyn(1, full[:1])),
              body_of([contents, (FRAME_INFO, encode_u32(2))]),  # copies from the fast-path frame
              body_of([(OBJECT_QUALITY, encode_object_quality(1, 1.0))] + dyn(3, full))]  # fmt: skip
    run_both(bodies)


@pytest.mark.parametrize("quality", [False, True])
def test_simulator_stream(quality: bool) -> None:
    rng = np.random.default_rng(3)
    pos = rng.normal(0, 100, (30, 5, 3))
    pos[rng.random((30, 5)) < 0.3] = np.nan
    sim = ViconSimulator(Recording(("A:x", "A:y", "B:x", "B:z", "B:w"), pos, 120.0, "mm"), object_quality=quality)
    bodies = [sim.encode(i, pos[i], with_statics=i % 10 == 0)[8:] for i in range(30)]
    slow = 1 + quality  # the first packet, and with quality the first ObjectQuality-only one
    s = run_both(bodies)
    assert s.fast_packets == 30 - slow
    s = run_both(bodies, subject="B")
    assert s.labels == ("x", "z", "w") and s.fast_packets == 30 - slow


def test_simulator_packets_match_the_generic_encoders() -> None:
    pos = np.array([[1.0, 2.0, 3.0], [np.nan, 0.0, 0.0], [4.0, 5.0, 6.0]])
    rec = Recording(("a", "b", "c"), pos[None], 100.0, "mm", name="Face")
    face = SubjectInfo(1, "Face", ((1, "a"), (2, "b"), (3, "c")), (Segment(0, 1, "Face"),), ((1, 1), (2, 1), (3, 1)))
    statics_objects = [
        (STREAM_INFO, encode_stream_info(1_350_000)),  # 100 Hz in the 135 MHz clock
        (APPLICATION_INFO, encode_application_info(True)),  # axis_up="y"
        (SUBJECT_INFO, encode_subject_info(face)),  # one subject named after the recording, ids 1..3
    ]
    quality_objects = [(OBJECT_QUALITY, encode_object_quality(1, 1.0))]
    for quality in (False, True):
        sim = ViconSimulator(rec, object_quality=quality, axis_up="y")
        for statics in (True, False):
            got = split_objects(sim.encode(0xFFFFFFFF, pos, statics)[8:])
            records = labeled_records(np.array([1, 1]), np.array([1, 3]), pos[[0, 2]], 7.0)
            dynamic = [
                (FRAME_INFO, encode_u32(0)),  # NO_FRAME is never sent
                (TIMECODE, encode_timecode(timecode_for(0xFFFFFFFF, 100.0))),
                (LABELED_RECONS, encode_labeled_recons(records)),
                (UNLABELED_RECONS, encode_unlabeled_recons(np.zeros(0, UNLABELED_RECON))),
            ]
            prefix = (statics_objects if statics else []) + (quality_objects if quality else [])
            table: dict[int, int] = {}
            for e, _ in prefix + dynamic + [(LATENCY_INFO, b"")]:
                table[e] = table.get(e, 0) + 1
            unchanged = {e for e, _ in statics_objects} if quality and not statics else set()
            want = prefix + dynamic
            assert [(e, bytes(p)) for e, p in got[: len(want)]] == want
            lat_enum, lat = got[len(want)]
            assert lat_enum == LATENCY_INFO and decode_latency_info(lat)[0][0] == "Simulator"
            assert [(e, bytes(p)) for e, p in got[len(want) + 1 :]] == [
                (CONTENTS, encode_contents(table, unchanged))
            ]


# -- generated streams ----------------------------------------------------------------------------------
SUBJECT_SETS = [
    [subject_info(1, "S", [(1, "a"), (2, "b"), (3, "c")])],
    [subject_info(1, "A", [(1, "m1"), (2, "m2")]), subject_info(9, "B", [(1, "m1"), (2, "m1")])],
    [subject_info(4_000_000_000, "H", [(3_000_000, "x"), (1, "y")])],
]
IDS = st.sampled_from([1, 9, 4_000_000_000, 5]), st.sampled_from([1, 2, 3, 3_000_000, 7])
COORD = st.sampled_from([0.0, 1.5, -2.25, 1e300, np.nan, np.inf])
STATIC_SETS = st.tuples(st.integers(0, 2), st.sampled_from([1_350_000, 0, 135_000]), st.booleans(), st.booleans())


@st.composite
def packet(draw: st.DrawFn) -> bytes:
    objects: list[tuple[int, bytes]] = []
    if draw(st.integers(0, 3)) == 0:
        which, period, app, quality = draw(STATIC_SETS)
        objects.append((STREAM_INFO, encode_stream_info(period)))
        objects += [(SUBJECT_INFO, raw) for raw in SUBJECT_SETS[which]]
        if app:
            objects.append((APPLICATION_INFO, encode_application_info(True)))
        if quality:
            objects.append((OBJECT_QUALITY, encode_object_quality(1, 0.5)))
    elif draw(st.integers(0, 3)) == 0:
        objects.append((OBJECT_QUALITY, encode_object_quality(1, 0.5)))
    if draw(st.integers(0, 5)):
        if draw(st.integers(0, 7)):
            objects.append((FRAME_INFO, encode_u32(draw(st.sampled_from([0, 1, 7, NO_FRAME])))))
        point = st.tuples(COORD, COORD, COORD)
        if draw(st.booleans()):
            rows = draw(st.lists(st.tuples(*IDS, point), max_size=6))
        else:  # subject 1's markers in label order, a prefix: the identity mapping and its near misses
            rows = [(1, m, p) for m, p in zip((1, 2, 3), draw(st.lists(point, max_size=3)), strict=False)]
        for _ in range(draw(st.sampled_from([1, 1, 1, 0, 2]))):
            objects.append((LABELED_RECONS, recons(rows)))
        if draw(st.booleans()):
            objects.append((TIMECODE, encode_timecode(timecode_for(draw(st.integers(0, 9)), 100.0))))
        if draw(st.booleans()):
            objects.append((LATENCY_INFO, encode_latency_info([("N", 0.25)] * draw(st.integers(0, 2)))))
        if draw(st.booleans()):
            unl = np.zeros(draw(st.integers(0, 2)), UNLABELED_RECON)
            unl["pos"] = 3.0
            objects.append((UNLABELED_RECONS, encode_unlabeled_recons(unl)))
        extra = draw(st.sampled_from([None, LOCAL_SEGMENTS, HARDWARE_FRAME_INFO, 11]))
        if extra is not None:
            objects.append((extra, encode_u32(5)))
    if draw(st.integers(0, 2)):
        unchanged = draw(st.sets(st.sampled_from([STREAM_INFO, SUBJECT_INFO, OBJECT_QUALITY,
                                                  FRAME_INFO, LABELED_RECONS, TIMECODE])))  # fmt: skip
        objects.append((CONTENTS, encode_contents({FRAME_INFO: 1}, unchanged)))
    if draw(st.integers(0, 4)) == 0:
        objects.append((PING, encode_ping(draw(st.integers(0, 3)))))
    if draw(st.integers(0, 9)) == 0:
        objects.append((OBJECT_ENUMS, encode_object_enums([1, 2, 5])))
    if draw(st.integers(0, 9)) == 0:
        objects.append((999, b"ignored"))
    raw = bytearray(body_of(draw(st.permutations(objects))))
    if raw and draw(st.integers(0, 7)) == 0:  # damage: a byte changed or the end cut off
        if draw(st.booleans()):
            raw[draw(st.integers(0, len(raw) - 1))] = draw(st.integers(0, 255))
        else:
            del raw[draw(st.integers(0, len(raw) - 1)) :]
    return bytes(raw)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(packet(), min_size=1, max_size=12), st.sampled_from([None, "B", "S"]))
def test_generated_streams_fast_equals_full(bodies: list[bytes], subject: str | None) -> None:
    run_both(bodies, subject)


def test_generated_streams_do_reach_the_fast_path() -> None:
    """Guards the property test above: a stream of repeated statics and plain frames is fast."""
    frame = [(FRAME_INFO, encode_u32(1)), (LABELED_RECONS, recons([(1, 2, (1.0, 2.0, 3.0))]))]
    statics = [(STREAM_INFO, encode_stream_info(1_350_000))] + [(SUBJECT_INFO, SUBJECT_SETS[0][0])]
    s = run_both([body_of(statics + frame), body_of(statics + frame), body_of(frame)])
    assert s.fast_packets == 2
