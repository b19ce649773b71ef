"""Completing one frame's face when markers are missing: which coordinates are gone, and what replaces them.

A frame's face is the stacked vector ``d`` (D = 3 n_face; the space's D_s coordinates first) with NaN for
every coordinate of a missing marker. A :class:`GapFiller` completes the displacement ``d - n`` from the
neutral face that the FAPs read:

- a marker of the viseme space missing: ``e`` from the visible space coordinates by the regularised least
  squares of :func:`~.pca.fill_solve_matrix` (:func:`~.pca.fill_into`), the missing coordinates from the
  reconstruction ``mu + T^T e``;
- a marker outside the space missing: at the neutral face (displacement 0).

What a visibility pattern needs (the visible columns of ``T``, their solve matrix, the missing indices and
labels) is computed once and cached (the last :data:`CACHE_MAX` patterns), so a marker that stays hidden
costs a dictionary look-up per frame, not a solve. The pipeline calls it only for frames with a gap; both
of its paths (one frame, a batch) call the same methods, so they fill alike.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .model import Model
from .pca import fill_into, fill_solve_matrix

#: visibility patterns kept (the oldest is dropped first)
CACHE_MAX = 64


@dataclass(frozen=True, slots=True)
class GapPattern:
    """What one visibility pattern of the face needs (:meth:`GapFiller.pattern`)."""

    visible: np.ndarray  # (D_s,) bool, the visible coordinates of the space
    tv: np.ndarray  # (K, V) the visible columns of T
    solve: np.ndarray  # (K, V) fill_solve_matrix: e = solve @ (d_v - mu_v)
    n_visible: int  # V // 3, the visible space markers
    missing_space: np.ndarray  # (M,) the missing coordinates of the space (indices into d_s)
    missing_other: np.ndarray  # the missing coordinates of the markers outside the space (indices into d)
    filled: tuple[str, ...]  # labels of the missing face markers


class GapFiller:
    """Fills the gaps of a model's face frames, with the patterns seen so far cached.

    Not thread-safe (the cache): one per pipeline.
    """

    def __init__(self, model: Model) -> None:
        space = model.space
        self._space = space
        self._labels = model.face_labels
        self._n_space = model.n_space
        self._components = np.ascontiguousarray(space.components)  # T (K, D_s)
        self._mean = space.mean  # mu (D_s,)
        self._neutral = np.ascontiguousarray(model.neutral.reshape(-1))  # n (D,)
        self._cache: dict[bytes, GapPattern] = {}

    def pattern(self, visible_markers: np.ndarray) -> GapPattern:
        """The cached :class:`GapPattern` of a visibility pattern ((n_face,) bool)."""
        key = visible_markers.tobytes()
        entry = self._cache.get(key)
        if entry is None:
            space = self._space
            ns = self._n_space
            visible = np.repeat(visible_markers[:ns], 3)
            tv = self._components[:, visible]
            labels = self._labels
            missing = ~np.repeat(visible_markers, 3)
            entry = GapPattern(
                visible=visible,
                tv=tv,
                solve=fill_solve_matrix(tv, space.eigenvalues, space.noise_variance),
                n_visible=int(visible_markers[:ns].sum()),
                missing_space=np.flatnonzero(missing[: 3 * ns]),
                missing_other=np.flatnonzero(missing[3 * ns :]) + 3 * ns,
                filled=tuple(labels[i] for i in np.flatnonzero(~visible_markers).tolist()),
            )
            if len(self._cache) >= CACHE_MAX:
                self._cache.pop(next(iter(self._cache)))
            self._cache[key] = entry
        return entry

    def fill_into(
        self, stab: np.ndarray, d: np.ndarray, e: np.ndarray, disp: np.ndarray
    ) -> tuple[float, tuple[str, ...]]:
        """A frame with gaps: e (K,) from the visible space coordinates of stab (n_face, 3) / d (D,) (a view
        of stab), and ``disp`` (D,) = d - n completed: missing space coordinates from ``mu + T^T e``, missing
        coordinates outside the space at the neutral face (0).

        Returns (the residual over the visible space markers, the filled labels).
        """
        gap = self.pattern(np.isfinite(stab).all(axis=1))
        np.subtract(d, self._neutral, out=disp)
        if gap.n_visible == 0:
            e[:] = 0.0
            residual = math.nan
        else:
            ds = self._mean.shape[0]
            r2 = fill_into(gap.solve, gap.tv, d[:ds][gap.visible] - self._mean[gap.visible], e)
            residual = math.sqrt(r2 / gap.n_visible)
        ms = gap.missing_space
        if ms.size:
            disp[ms] = self._mean[ms] + e @ self._components[:, ms] - self._neutral[ms]
        disp[gap.missing_other] = 0.0
        return residual, gap.filled

    def fill_other(self, stab: np.ndarray, disp: np.ndarray) -> tuple[str, ...]:
        """Every space marker visible, some others missing: their ``disp`` coordinates (NaN) set to 0 (the
        neutral face); returns the filled labels."""
        gap = self.pattern(np.isfinite(stab).all(axis=1))
        disp[gap.missing_other] = 0.0
        return gap.filled
