"""The raw measures a model allows: the formulas turned into weights on the inputs ``x = [e, o]``.

    r = W (x - x_n),  x_n = [e_n, 0]            W: (n_shape, K + D_o)

A term on a marker of the viseme space weighs the coordinates ``e`` through the reconstruction ``p = mu + T^T
e`` (relative to the reconstructed neutral face ``e_n = T (neutral - mu)``); a term on a face marker outside
the space weighs its stabilised displacement ``o`` from the neutral face directly. The jaw-relative shapes
subtract ``c j`` with ``c = cov(m, j) / var(j)`` from the model's eigen-decomposition.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import TYPE_CHECKING

import numpy as np

from ..fap import DIRECTIONS
from .formulas import SHAPE_TABLE, UNMEASURABLE, Term
from .names import INDEX

if TYPE_CHECKING:
    from ..model import Model


@dataclass(frozen=True, eq=False)
class Measures:
    """The raw measures of a model: ``r = W (x - x_n)`` with ``x = [e, o]``, one row per measurable shape.

    Attributes:
        shapes: the measured shapes, in :data:`SHAPES` order.
        W: (n, K + D_o) float64: the viseme-space coordinates' weights, then those of the displacements
            of the D_o / 3 face markers outside the space (model order, x y z each).
        e_n: (K,) the neutral face's coordinates; x_n = [e_n, 0] (:attr:`x_n`).
        nominal: (n,) nominal full scales; jaw_slope: {shape: c} for the ``minus_jaw`` shapes.
        skipped: {shape: why not measured} for every other shape.
    """

    shapes: tuple[str, ...]
    W: np.ndarray
    e_n: np.ndarray
    nominal: np.ndarray
    jaw_slope: Mapping[str, float]
    skipped: Mapping[str, str]

    @property
    def k(self) -> int:
        """K, the viseme-space coordinates among the inputs."""
        return int(self.e_n.shape[0])

    @property
    def x_n(self) -> np.ndarray:
        """(K + D_o,) the neutral face's inputs ``[e_n, 0]``."""
        return np.concatenate([self.e_n, np.zeros(self.W.shape[1] - self.k)])

    def inputs(self, e: np.ndarray, other: np.ndarray | None = None) -> np.ndarray:
        """``x = [e, o]``: (..., K) coordinates and (..., D_o) outside displacements (None: the neutral
        face; NaN: a missing marker, counted as neutral) -> (..., K + D_o), a new array."""
        e = np.asarray(e, dtype=np.float64)
        x = np.zeros(e.shape[:-1] + (self.W.shape[1],))
        x[..., : self.k] = e
        if other is not None:
            x[..., self.k :] = np.nan_to_num(np.asarray(other, dtype=np.float64), nan=0.0)
        return x

    def raw(self, x: np.ndarray) -> np.ndarray:
        """(..., K + D_o) inputs ``[e, o]`` -> (..., n) raw measures (X0 fractions)."""
        return (np.asarray(x, dtype=np.float64) - self.x_n) @ self.W.T


def _marker_rows(model: Model, terms: Sequence[Term]) -> np.ndarray | str:
    """The (3 n_face,) stacked-face vector of a sum of terms, or why it cannot be built."""
    pts = model.points_index
    vec = np.zeros(3 * model.n_face)
    for term in terms:
        if term.point not in pts:
            return f"no marker at feature point {term.point}"
        if term.fapu not in model.fapu:
            return f"unit {term.fapu} unknown for this layout"
        axis, sign = DIRECTIONS[term.direction]
        vec[3 * pts[term.point] + axis] += term.weight * sign / model.fapu[term.fapu]
    return vec


def measures(model: Model) -> Measures:
    """The raw measures the model's layout and FAPUs allow (the rest are listed in ``skipped``).

    A term on a space marker weighs the viseme-space coordinates (through ``T``), one on a marker outside
    the space weighs that marker's stabilised displacement directly.
    """
    sp = model.space
    comp = np.asarray(sp.components, dtype=np.float64)  # (K, D_s)
    lam = np.asarray(sp.eigenvalues, dtype=np.float64)
    ds = sp.dim
    e_n = sp.project(model.neutral[: model.n_space].reshape(-1))
    jaw = _marker_rows(model, (Term("2.1", "down", "MNS0"),))
    if not isinstance(jaw, str) and jaw[ds:].any():
        jaw = "feature point 2.1 is outside the viseme space (the jaw slope comes from the space's variance)"
    jaw_w = None if isinstance(jaw, str) else comp @ jaw[:ds]  # (K,)
    shapes, rows, nominal, slopes = [], [], [], {}
    skipped: dict[str, str] = dict(UNMEASURABLE)
    for sd in SHAPE_TABLE:
        vec = _marker_rows(model, sd.terms)
        if isinstance(vec, str):
            skipped[sd.shape] = vec
            continue
        w = np.concatenate([comp @ vec[:ds], vec[ds:]])
        if sd.minus_jaw:
            if jaw_w is None:
                skipped[sd.shape] = f"needs the jaw opening: {jaw}"
                continue
            if vec[ds:].any():
                skipped[sd.shape] = "subtracts the jaw: needs its points inside the viseme space"
                continue
            var_j = float(jaw_w @ (lam * jaw_w))
            c = float(w[: sp.k] @ (lam * jaw_w)) / var_j if var_j > 0 else 0.0
            w[: sp.k] -= c * jaw_w
            slopes[sd.shape] = c
        shapes.append(sd.shape)
        rows.append(w)
        nominal.append(sd.nominal)
    order = sorted(range(len(shapes)), key=lambda i: INDEX[shapes[i]])
    return Measures(
        shapes=tuple(shapes[i] for i in order),
        W=np.array([rows[i] for i in order]).reshape(len(order), sp.k + 3 * model.n_face - ds),
        e_n=e_n,
        nominal=np.array([nominal[i] for i in order], dtype=np.float64),
        jaw_slope=MappingProxyType(slopes),
        skipped=MappingProxyType(dict(sorted(skipped.items(), key=lambda kv: INDEX[kv[0]]))),
    )
