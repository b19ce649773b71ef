"""GapFiller on the bundled jaw model: the fill against the MAP estimate solved here, the neutral outside
markers, the pattern cache and its bound."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tests.helpers import ROOT
from visemespace.daemon.core.gapfill import CACHE_MAX, GapFiller
from visemespace.daemon.core.model import Model
from visemespace.daemon.core.stabilise import stabilise_batch
from visemespace.drivers.recordings import load_recording

DATA = ROOT / "daemon" / "data"


@pytest.fixture(scope="module")
def frames() -> tuple[Model, np.ndarray]:
    """The model and (n, n_face, 3) stabilised faces of the bundled take (every marker seen)."""
    model = Model.load(DATA / "jaw-model.npz")
    rec = load_recording(DATA / "jaw.c3d").converted(model.units)
    pos = rec.positions[:, rec.indices(model.labels)][::40]
    face, _, ok = stabilise_batch(pos[:, : model.n_head], pos[:, model.n_head :], model.head_neutral)
    face = face[ok & np.isfinite(face).all(axis=(1, 2))]
    assert face.shape[0] >= 5
    return model, face


def test_a_missing_space_marker_is_the_map_estimate_and_its_reconstruction(frames) -> None:
    model, faces = frames
    sp = model.space
    n = model.neutral.reshape(-1)
    filler = GapFiller(model)
    for face in faces[:5]:
        stab = face.copy()
        stab[[1, 8]] = np.nan  # Mouth_Down and Chin, inside the space
        d = stab.reshape(-1)
        e = np.zeros(sp.k)
        disp = np.zeros(d.shape)
        residual, filled = filler.fill_into(stab, d, e, disp)
        # the MAP estimate solved directly: (T_v T_v^T + sigma^2 Lambda^-1) e = T_v (d_v - mu_v)
        vis = np.isfinite(d[: sp.dim])
        tv = sp.components[:, vis]
        dv = d[: sp.dim][vis] - sp.mean[vis]
        want = np.linalg.solve(tv @ tv.T + sp.noise_variance * np.diag(1.0 / sp.eigenvalues), tv @ dv)
        np.testing.assert_allclose(e, want, rtol=1e-9, atol=1e-9)
        assert filled == ("Mouth_Down", "Chin")
        assert residual == pytest.approx(math.sqrt(float(((dv - want @ tv) ** 2).sum()) / (model.n_space - 2)))
        recon = sp.mean + want @ sp.components
        missing = ~vis
        np.testing.assert_allclose(disp[: sp.dim][missing], (recon - n[: sp.dim])[missing], atol=1e-9)
        np.testing.assert_array_equal(disp[: sp.dim][vis], (d - n)[: sp.dim][vis])
        np.testing.assert_array_equal(disp[sp.dim :], (d - n)[sp.dim :])


def test_missing_markers_outside_the_space_are_at_the_neutral_face(frames) -> None:
    model, faces = frames
    stab = faces[0].copy()
    stab[[model.n_space, model.n_face - 1]] = np.nan  # NoseHead, Reyebrow_Outside
    d = stab.reshape(-1)
    disp = d - model.neutral.reshape(-1)
    assert GapFiller(model).fill_other(stab, disp) == ("NoseHead", "Reyebrow_Outside")
    assert np.isfinite(disp).all()
    gone = np.repeat(~np.isfinite(stab).all(axis=1), 3)
    assert (disp[gone] == 0.0).all() and gone.sum() == 6


def test_no_space_marker_seen_gives_the_mean_face(frames) -> None:
    model, faces = frames
    stab = faces[0].copy()
    stab[: model.n_space] = np.nan
    e = np.full(model.space.k, 7.0)
    disp = np.zeros(3 * model.n_face)
    residual, filled = GapFiller(model).fill_into(stab, stab.reshape(-1), e, disp)
    assert math.isnan(residual) and (e == 0.0).all() and len(filled) == model.n_space
    np.testing.assert_allclose(disp[: model.space.dim], model.space.mean - model.neutral.reshape(-1)[: model.space.dim])


def test_patterns_are_cached_and_the_oldest_dropped(frames) -> None:
    model, _ = frames
    filler = GapFiller(model)

    def pattern(i: int) -> np.ndarray:
        v = np.ones(model.n_face, dtype=bool)
        v[[i % model.n_face, (i // model.n_face + 1 + i) % model.n_face]] = False
        return v

    first = filler.pattern(pattern(0))
    assert filler.pattern(pattern(0)) is first
    seen = {pattern(0).tobytes()}
    i = 1
    while len(seen) < CACHE_MAX + 1:  # CACHE_MAX more distinct patterns push the first one out
        if pattern(i).tobytes() not in seen:
            seen.add(pattern(i).tobytes())
            filler.pattern(pattern(i))
        i += 1
    again = filler.pattern(pattern(0))
    assert again is not first and again.filled == first.filled
    np.testing.assert_array_equal(again.solve, first.solve)
