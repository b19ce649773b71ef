"""The per-frame map: measures, calibration and tuning folded into one matrix, and the stage that applies it.

    w = clip(M [e, o, 1], 0, 1),  then the tuning        M: (52, K + D_o + 1)

Per frame this is one product with a homogeneous ``[e, o, 1]`` into the 52-vector plus a clip (and three more
numpy calls if any shape is tuned), on buffers the :class:`BlendshapeStage` allocates once. The shapes the
markers cannot measure (eye gaze, tongue) stay 0.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import TYPE_CHECKING

import numpy as np

from .calibration import Calibration, complete_calibration, stored_calibration, variance_calibration
from .errors import BlendshapeError
from .names import INDEX, N_SHAPES
from .raw_measures import Measures, measures
from .tuning import Tuning

if TYPE_CHECKING:
    from ..model import Model

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class BlendshapeMap:
    """The 52 coefficients as ``clip(M [e, o, 1], 0, 1)`` (then the tuning), ready for the frame loop.

    Attributes:
        measures: the raw measures; calibration: the dead zones and full scales used.
        tuning: {shape: Tuning} for the tuned shapes.
        M: (52, K + D_o + 1) float64; rows of unmeasured shapes are 0.
        gain, offset, curve: (52,) the tuning as arrays (1, 0, 1 where untuned).
    """

    measures: Measures
    calibration: Calibration
    tuning: Mapping[str, Tuning] = field(default_factory=dict)
    M: np.ndarray = field(init=False)
    gain: np.ndarray = field(init=False, repr=False)
    offset: np.ndarray = field(init=False, repr=False)
    curve: np.ndarray = field(init=False, repr=False)
    tuned: bool = field(init=False, repr=False)
    curved: bool = field(init=False, repr=False)

    def __post_init__(self) -> None:
        meas, cal = self.measures, self.calibration
        k = meas.W.shape[1]
        x_n = meas.x_n
        m = np.zeros((N_SHAPES, k + 1))
        for i, shape in enumerate(meas.shapes):
            j = INDEX[shape]
            lo, hi = cal.lo[j], cal.hi[j]
            if not (np.isfinite(lo) and np.isfinite(hi)):
                raise BlendshapeError(f"the calibration has no full scale for {shape}")
            inv = 1.0 / (hi - lo)
            m[j, :k] = meas.W[i] * inv
            m[j, k] = -(float(meas.W[i] @ x_n) + lo) * inv
        object.__setattr__(self, "M", m)
        tuned = {s: t for s, t in self.tuning.items() if t != Tuning()}
        for s in tuned:
            if s not in meas.shapes:
                raise BlendshapeError(f"{s} is tuned but not measured: {meas.skipped.get(s, 'unknown shape')}")
        object.__setattr__(self, "tuning", MappingProxyType(tuned))
        gain, offset, curve = np.ones(N_SHAPES), np.zeros(N_SHAPES), np.ones(N_SHAPES)
        for s, t in tuned.items():
            gain[INDEX[s]], offset[INDEX[s]], curve[INDEX[s]] = t.gain, t.offset, t.curve
        object.__setattr__(self, "gain", gain)
        object.__setattr__(self, "offset", offset)
        object.__setattr__(self, "curve", curve)
        object.__setattr__(self, "tuned", bool(tuned))
        object.__setattr__(self, "curved", bool((curve != 1.0).any()))

    @property
    def shapes(self) -> tuple[str, ...]:
        """The measured shapes (the other coefficients are always 0)."""
        return self.measures.shapes

    def values(self, x: np.ndarray) -> np.ndarray:
        """(..., K + D_o) inputs ``[e, o]`` (:meth:`Measures.inputs`) -> (..., 52) coefficients in 0..1,
        :data:`SHAPES` order."""
        k = self.M.shape[1] - 1
        w = np.asarray(x, dtype=np.float64) @ self.M[:, :k].T + self.M[:, k]
        np.clip(w, 0.0, 1.0, out=w)
        return self.tune(w)

    def tune(self, w: np.ndarray) -> np.ndarray:
        """Apply the tuning in place to calibrated coefficients (..., 52); returns ``w``."""
        if self.tuned:
            if self.curved:
                np.power(w, self.curve, out=w)
            w *= self.gain
            w += self.offset
            np.maximum(w, 0.0, out=w)
            np.minimum(w, 1.0, out=w)
        return w


class BlendshapeStage:
    """The per-frame step: ``__call__(pcs, other)`` fills and returns one preallocated (52,) buffer.

    Not thread-safe (one buffer); the returned array is REUSED by the next call: copy what you keep.
    """

    def __init__(self, bmap: BlendshapeMap) -> None:
        self.map = bmap
        n = bmap.M.shape[1] - 1
        k = bmap.measures.k
        self._e1 = np.ones(n + 1)
        self._ev = self._e1[:k]
        self._ov = self._e1[k:n]
        self._out = np.zeros(N_SHAPES)

    def __call__(self, pcs: np.ndarray, other: np.ndarray | None = None) -> np.ndarray:
        """(K,) viseme-space coordinates and (D_o,) displacements of the markers outside the space from
        the neutral face (no NaN; None: the neutral face) -> (52,) coefficients (the stage's buffer)."""
        self._ev[:] = pcs
        if other is None:
            self._ov[:] = 0.0
        else:
            self._ov[:] = other
        out = self._out
        np.dot(self.map.M, self._e1, out=out)
        np.maximum(out, 0.0, out=out)  # two ufuncs: np.clip's wrapper costs several times more
        np.minimum(out, 1.0, out=out)
        return self.map.tune(out)

    def batch(self, pcs: np.ndarray, other: np.ndarray | None = None) -> np.ndarray:
        """(B, K) and (B, D_o) (or None) -> (B, 52), a new array; row i equals ``__call__(pcs[i],
        other[i])`` to rounding."""
        return self.map.values(self.map.measures.inputs(pcs, other))


def build(model: Model, tuning: Mapping[str, Tuning] | None = None,
          calibration: Calibration | None = None) -> BlendshapeMap:
    """The model's blendshape map: ``calibration``, else the model's stored one, else the variance fallback
    (which also fills the shapes a stored calibration lacks, with a warning).

    Raises:
        BlendshapeError: a tuning for a shape this layout cannot measure, or a calibration without a full
            scale for a measured shape.
    """
    meas = measures(model)
    cal = calibration or stored_calibration(model)
    if cal is None:
        log.warning("model has no blendshape calibration (train it again, or run `visemespace calibrate TAKE "
                    "--model M`): full scales estimated from the model's variance")
        cal = variance_calibration(meas, model.space.eigenvalues)
    else:
        cal = complete_calibration(meas, cal, model.space.eigenvalues)
    return BlendshapeMap(meas, cal, dict(tuning or {}))
