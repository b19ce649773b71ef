"""Pipeline.process_batch equals Pipeline.process, for any split of a take into batches.

The live worker processes frames that backed up as one batch; ``visemespace fap`` processes frame by
frame. The project promises identical FAPs either way: FAP integers, head states, filled labels and clamp
counts are compared exactly; the floats (pcs, residuals) come from different BLAS calls (a stacked product
against a single one, and another CPU's kernel), so they are compared within 1e-9. Tested on the bundled
real take with gaps and on a synthetic take with occlusions, a missing head marker, held and lost frames.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from tests.helpers import ROOT
from visemespace.daemon.core.layout import load_layout
from visemespace.daemon.core.model import Model
from visemespace.daemon.core.pipeline import BATCH_FIT_MIN, BATCH_MIN, HeadState, Pipeline
from visemespace.daemon.core.stabilise import centre_target, fit_rigid_centred
from visemespace.daemon.core.stabilise_batch import fit_rigid_centred_frames
from visemespace.daemon.core.synthetic import synthetic_face
from visemespace.daemon.core.train import train
from visemespace.drivers.recordings import load_recording

DATA = Path(__file__).resolve().parents[2] / "daemon" / "data"
MPEG4_14 = ROOT / "configs" / "layouts" / "mpeg4-14.toml"

Frames = list[tuple[list[int], list[float], str, tuple[str, ...], float, float, int]]
TOL = {"rtol": 1e-9, "atol": 1e-9}


def one_by_one(model: Model, pos: np.ndarray, t: np.ndarray) -> Frames:
    pipe = Pipeline(model, hold_time=0.05)
    out = []
    for i in range(len(pos)):
        r = pipe.process(pos[i], float(t[i]))
        out.append((r.faps.tolist(), r.pcs.tolist(), r.head, r.filled, r.residual, r.head_residual, r.clamped))
    return out


def batched(model: Model, pos: np.ndarray, t: np.ndarray, cuts: list[int]) -> Frames:
    pipe = Pipeline(model, hold_time=0.05)
    out = []
    bounds = [0, *sorted(set(c for c in cuts if 0 < c < len(pos))), len(pos)]
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        r = pipe.process_batch(pos[a:b], t[a:b])
        assert r.faps.shape == (b - a, len(model.fap_map.numbers)) and r.faps.dtype == np.int32
        for i in range(b - a):
            out.append((r.faps[i].tolist(), r.pcs[i].tolist(), r.head[i], r.filled[i], float(r.residual[i]),
                        float(r.head_residual[i]), int(r.clamped[i])))
    return out


def _assert_same(ref: Frames, got: Frames) -> None:
    """FAPs, head states, filled labels, clamp counts exactly; pcs and residuals within :data:`TOL` (NaN = NaN)."""
    assert len(ref) == len(got)
    for i, (a, b) in enumerate(zip(ref, got, strict=True)):
        assert (a[0], a[2], a[3], a[6]) == (b[0], b[2], b[3], b[6]), f"frame {i} differs: {a} != {b}"
        np.testing.assert_allclose(b[1], a[1], **TOL, err_msg=f"pcs of frame {i}")
        np.testing.assert_allclose([b[4], b[5]], [a[4], a[5]], **TOL, err_msg=f"residuals of frame {i}")


@pytest.fixture(scope="module")
def jaw() -> tuple[Model, np.ndarray, np.ndarray]:
    model = Model.load(DATA / "jaw-model.npz")
    rec = load_recording(DATA / "jaw.c3d").slice(600, 1200)
    pos = rec.select(model.labels).astype(np.float64)
    nh = model.n_head
    pos[40:70, nh + 5] = np.nan  # a face marker occluded
    pos[90:100, nh : nh + 4] = np.nan  # several at once
    pos[130:160, 1] = np.nan  # one head marker missing: fit on the other three
    pos[200:203, :nh] = np.nan  # the whole head for 3 frames (held: 50 ms hold at 60 Hz)
    pos[250:260, :nh] = np.nan  # the whole head for 10 frames: held, then lost
    pos[300, nh::2] = np.nan  # half the face in one frame
    pos[350:420, :] = np.nan  # nothing at all: held, then lost, then back
    t = np.arange(len(pos)) / rec.rate
    return model, pos, t


@pytest.fixture(scope="module")
def synth() -> tuple[Model, np.ndarray, np.ndarray]:
    layout = load_layout(MPEG4_14)
    train_rec, _ = synthetic_face(20, 120, noise=0.05, seed=20)
    model, _ = train([train_rec], layout)
    rec, _ = synthetic_face(6, 120, noise=0.2, occlusion=0.1, seed=21)
    pos = rec.select(model.labels).astype(np.float64)
    pos[100:110, : model.n_head] = np.nan  # held, then lost (hold 50 ms = 6 frames at 120 Hz)
    pos[300:320, 0] = np.nan
    t = np.arange(len(pos)) / rec.rate
    return model, pos, t


@pytest.mark.parametrize("size", [1, 5, 7, 16, 64, 256, 10_000])
@pytest.mark.parametrize("take", ["jaw", "synth"])
def test_batches_of_fixed_size_equal_one_by_one(take: str, size: int, request: pytest.FixtureRequest) -> None:
    model, pos, t = request.getfixturevalue(take)
    ref = one_by_one(model, pos, t)
    assert {r[2] for r in ref} == {"ok", "held", "lost"}  # the take exercises every head state
    assert any(r[3] for r in ref)  # and gap filling
    _assert_same(ref, batched(model, pos, t, list(range(size, len(pos), size))))


@pytest.fixture(scope="module")
def jaw_one_by_one(jaw: tuple[Model, np.ndarray, np.ndarray]) -> Frames:
    """The jaw take through process() frame by frame, computed once for every example below."""
    return one_by_one(*jaw)


@settings(max_examples=15, deadline=None)
@given(cuts=st.lists(st.integers(min_value=1, max_value=599), max_size=25))
def test_random_batch_splits_equal_one_by_one(
    jaw: tuple[Model, np.ndarray, np.ndarray], jaw_one_by_one: Frames, cuts: list[int]
) -> None:
    model, pos, t = jaw
    _assert_same(jaw_one_by_one, batched(model, pos, t, cuts))


def test_mixing_process_and_process_batch_carries_the_head_state(jaw) -> None:
    model, pos, t = jaw
    ref = one_by_one(model, pos, t)
    pipe = Pipeline(model, hold_time=0.05)
    got: Frames = []
    i = 0
    single = None
    for n in [1, 80, 1, 1, 120, 3, 195, 199]:  # the whole head goes missing across these boundaries
        if n == 1:
            single = r = pipe.process(pos[i], float(t[i]))
            got.append((r.faps.tolist(), r.pcs.tolist(), r.head, r.filled, r.residual, r.head_residual,
                        r.clamped))
        else:
            got.extend(batched_on(pipe, pos[i : i + n], t[i : i + n]))
        i += n
    assert i == len(pos)
    _assert_same(ref, got)
    # After a batch the single-frame state is the last row's: the FrameResult process() returned (and
    # reuses), face() and head_pose(). BATCH_MIN + 3 frames take the batch path, not process() per frame.
    assert single is not None
    last = pipe.process_batch(pos[-BATCH_MIN - 3 :], t[-BATCH_MIN - 3 :] + 100.0)
    assert single.faps.tolist() == last.faps[-1].tolist() and single.head == last.head[-1]
    assert single.pcs.tolist() == last.pcs[-1].tolist() and single.filled == last.filled[-1]
    assert single.clamped == last.clamped[-1]
    np.testing.assert_array_equal(pipe.face(), model.faces(last.pcs[-1]))
    np.testing.assert_array_equal(pipe.head_pose(), last.pose[-1])


def batched_on(pipe: Pipeline, pos: np.ndarray, t: np.ndarray) -> Frames:
    r = pipe.process_batch(pos, t)
    return [(r.faps[i].tolist(), r.pcs[i].tolist(), r.head[i], r.filled[i], float(r.residual[i]),
             float(r.head_residual[i]), int(r.clamped[i])) for i in range(len(pos))]


def test_batch_head_fit_is_the_scalar_fit_bit_for_bit(jaw) -> None:
    model, pos, _ = jaw
    dc, (bx, by, bz), gb = centre_target(model.head_neutral.tolist())
    rng = np.random.default_rng(3)
    base = pos[0, : model.n_head]
    rot = Rotation.random(3000, random_state=4).as_matrix()  # every orientation, 180-degree turns included
    heads = np.einsum("bij,mj->bmi", rot, base) + rng.normal(size=(3000, 1, 3)) * 300
    heads += rng.normal(size=heads.shape) * 0.5
    heads[::97, 2] = heads[::97, 1]  # coincident markers (still fit: 3 distinct)
    heads[::89, :] = heads[::89, :1]  # all coincident: degenerate
    heads[::83, 0, 1] = np.nan
    heads = np.concatenate([pos[:, : model.n_head], heads])
    r, tr, rms, ok = fit_rigid_centred_frames(heads, dc, bx, by, bz, gb)
    far = 0
    for i in range(len(heads)):
        fit = fit_rigid_centred(heads[i].tolist(), dc, bx, by, bz, gb)
        if not ok[i]:
            assert fit is None, f"frame {i}: the batch solve gave up where the scalar one did not"
            continue
        assert fit is not None
        assert tuple(r[i].tolist()) == fit[0] and tuple(tr[i].tolist()) == fit[1] and float(rms[i]) == fit[2], i
        far += r[i, 0] + r[i, 4] + r[i, 8] < -0.6  # trace of R below 1 - 2 * 0.8: the far-turn eigenvector rows
    assert far > 100
    assert (~ok).sum() >= 60  # the degenerate and NaN frames


def test_batch_rejects_a_wrong_shape(jaw) -> None:
    model, pos, t = jaw
    with pytest.raises(ValueError, match="positions must be"):
        Pipeline(model).process_batch(pos[:5, :-1], t[:5])


def test_batch_thresholds_are_within_the_tested_sizes() -> None:
    # size 5 tests process() per frame, 7 and 16 the batch with scalar fits, 64 and up the batch solve
    assert 5 < BATCH_MIN <= 7 and 16 < BATCH_FIT_MIN <= 64


def test_lost_frames_in_a_batch_give_the_neutral_face(jaw) -> None:
    model, pos, t = jaw
    res = Pipeline(model, hold_time=0.0).process_batch(np.full((3, *pos.shape[1:]), np.nan), t[:3])
    ref = Pipeline(model, hold_time=0.0).process(pos[0] * np.nan, 0.0)
    assert res.head == ["lost"] * 3 and res.faps.tolist() == [ref.faps.tolist()] * 3
    assert np.isnan(res.residual).all()


def test_restore_undoes_a_batch_and_the_state_is_a_copy(jaw) -> None:
    model, pos, t = jaw
    ref = Pipeline(model, hold_time=0.05)
    pipe = Pipeline(model, hold_time=0.05)
    ref.process_batch(pos[:80], t[:80])
    pipe.process_batch(pos[:80], t[:80])
    saved = pipe.state()
    before = saved.pose.tolist()
    pipe.process_batch(pos[80:200], t[80:200])  # moves the pose (and the state's copy must not move)
    assert saved.pose.tolist() == before and pipe.state().pose.tolist() != before
    pipe.restore(saved)
    assert pipe.state().have_pose == ref.state().have_pose and pipe.state().last_ok_t == ref.state().last_ok_t
    _assert_same(batched_on(ref, pos[80:], t[80:]), batched_on(pipe, pos[80:], t[80:]))
    fresh = Pipeline(model).state()
    assert not fresh.have_pose and fresh.last_ok_t == -np.inf
    with pytest.raises(AttributeError):
        fresh.have_pose = True  # type: ignore[misc]


def test_head_states_are_the_enum_and_equal_the_plain_strings(jaw) -> None:
    model, pos, t = jaw
    res = Pipeline(model, hold_time=0.0).process_batch(np.full((3, *pos.shape[1:]), np.nan), t[:3])
    assert all(type(h) is HeadState for h in res.head)
    assert Pipeline(model).process(pos[0], 0.0).head is HeadState.OK
    assert [str(s) for s in HeadState] == ["ok", "held", "lost"] and HeadState.HELD == "held"
