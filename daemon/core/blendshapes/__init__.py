"""ARKit's 52 blendshape coefficients from the stabilised face: the mapping, its calibration and tuning.

Every shape the markers can measure is a *raw measure*: a sum of feature-point displacements from the
neutral face along MPEG-4 directions, each divided by a FAPU distance X0 (so 1.0 = one X0), i.e. the same
quantity as an unrounded FAP divided by 1024 (``docs/blendshapes.md`` has the table). A measure reads two
inputs, stacked as ``x = [e, o]``:

- the markers of the viseme space (layout ``[face] space``) through their reconstruction ``p = mu + T^T e``,
  so that part is affine in the viseme-space coordinates ``e`` and taken relative to the *reconstructed*
  neutral face ``e_n = T (neutral - mu)``;
- the face markers outside the space (eyes, brows, nose on the shipped layouts) straight from the
  stabilised markers, as their displacements ``o = d_o - n_o`` from the neutral face (D_o = 3 x their
  count; a missing marker counts as at the neutral face): the input the direct FAPs of those markers use,
  so these shapes follow the markers exactly.

    r = W (x - x_n),  x_n = [e_n, 0]            W: (n_shape, K + D_o)

so the neutral face (and a "lost" frame: ``e_n`` and ``o = 0``) gives exactly 0. Two shapes
(``mouthClose``, ``mouthLowerDown*``) subtract the part of their measure that the jaw explains: ``r = m -
c j`` with ``j`` the jaw opening and ``c = cov(m, j) / var(j)`` over the training data, computed from the
model's eigen-decomposition.

Calibration turns ``r`` into a coefficient: a dead zone ``lo`` (the jitter of the neutral face) and a full
scale ``hi`` (what the performer's range of motion reaches), then the per-shape tuning (gain, offset, curve):

    w = clip((r - lo) / (hi - lo), 0, 1);   w = clip(gain * w ** curve + offset, 0, 1)

Per frame this is one product with a homogeneous ``[e, o, 1]`` into the 52-vector plus a clip (and three more
numpy calls if any shape is tuned). The shapes the markers cannot measure (eye gaze, tongue) stay 0.

"Left"/"Right" follow Apple's definition: ARKit computes the shapes on the captured (unmirrored) camera image
and names a side by where it appears in that image, so ``eyeBlinkLeft`` is the performer's *right* eye
(MPEG-4 points x.2/x.4/x.6, the face's own right). Movements sideways are mirrored the same way:
``jawLeft`` moves the jaw toward the performer's right.
"""

from __future__ import annotations

import enum
import logging
import math
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import TYPE_CHECKING

import numpy as np

from ..fap import DIRECTIONS

if TYPE_CHECKING:
    from ....drivers.recordings import Recording
    from ..model import Model

log = logging.getLogger(__name__)


class Shape(enum.StrEnum):
    """ARKit's 52 blendshape names (lowerCamelCase), in Unreal's ``EARFaceBlendShape`` order."""

    eyeBlinkLeft = "eyeBlinkLeft"
    eyeLookDownLeft = "eyeLookDownLeft"
    eyeLookInLeft = "eyeLookInLeft"
    eyeLookOutLeft = "eyeLookOutLeft"
    eyeLookUpLeft = "eyeLookUpLeft"
    eyeSquintLeft = "eyeSquintLeft"
    eyeWideLeft = "eyeWideLeft"
    eyeBlinkRight = "eyeBlinkRight"
    eyeLookDownRight = "eyeLookDownRight"
    eyeLookInRight = "eyeLookInRight"
    eyeLookOutRight = "eyeLookOutRight"
    eyeLookUpRight = "eyeLookUpRight"
    eyeSquintRight = "eyeSquintRight"
    eyeWideRight = "eyeWideRight"
    jawForward = "jawForward"
    jawLeft = "jawLeft"
    jawRight = "jawRight"
    jawOpen = "jawOpen"
    mouthClose = "mouthClose"
    mouthFunnel = "mouthFunnel"
    mouthPucker = "mouthPucker"
    mouthLeft = "mouthLeft"
    mouthRight = "mouthRight"
    mouthSmileLeft = "mouthSmileLeft"
    mouthSmileRight = "mouthSmileRight"
    mouthFrownLeft = "mouthFrownLeft"
    mouthFrownRight = "mouthFrownRight"
    mouthDimpleLeft = "mouthDimpleLeft"
    mouthDimpleRight = "mouthDimpleRight"
    mouthStretchLeft = "mouthStretchLeft"
    mouthStretchRight = "mouthStretchRight"
    mouthRollLower = "mouthRollLower"
    mouthRollUpper = "mouthRollUpper"
    mouthShrugLower = "mouthShrugLower"
    mouthShrugUpper = "mouthShrugUpper"
    mouthPressLeft = "mouthPressLeft"
    mouthPressRight = "mouthPressRight"
    mouthLowerDownLeft = "mouthLowerDownLeft"
    mouthLowerDownRight = "mouthLowerDownRight"
    mouthUpperUpLeft = "mouthUpperUpLeft"
    mouthUpperUpRight = "mouthUpperUpRight"
    browDownLeft = "browDownLeft"
    browDownRight = "browDownRight"
    browInnerUp = "browInnerUp"
    browOuterUpLeft = "browOuterUpLeft"
    browOuterUpRight = "browOuterUpRight"
    cheekPuff = "cheekPuff"
    cheekSquintLeft = "cheekSquintLeft"
    cheekSquintRight = "cheekSquintRight"
    noseSneerLeft = "noseSneerLeft"
    noseSneerRight = "noseSneerRight"
    tongueOut = "tongueOut"


#: the 52 names in Unreal's order (lowerCamelCase, ARKit's spelling)
SHAPES: tuple[str, ...] = tuple(s.value for s in Shape)
N_SHAPES = len(SHAPES)
INDEX: Mapping[str, int] = MappingProxyType({name: i for i, name in enumerate(SHAPES)})


def unreal_name(shape: str) -> str:
    """``jawOpen`` -> ``JawOpen`` (Unreal's ``EARFaceBlendShape`` spelling)."""
    return shape[:1].upper() + shape[1:]


@dataclass(frozen=True)
class Term:
    """One displacement in a raw measure: ``weight * (p[point] - neutral[point]) . direction / X0[fapu]``."""

    point: str
    direction: str
    fapu: str
    weight: float = 1.0


@dataclass(frozen=True)
class ShapeDef:
    """How one shape is measured.

    Attributes:
        shape: the ARKit name.
        terms: the displacements summed into the raw measure.
        minus_jaw: subtract the part of the measure the jaw opening explains (``m - c j``).
        nominal: a typical full-scale raw measure (X0 fractions), the floor of a calibrated full scale
            (:data:`MIN_SCALE` of it) so that a shape a take never exercises cannot saturate on noise.
        limits: what limits the measure (for ``docs/blendshapes.md`` and ``calibrate``'s report).
    """

    shape: str
    terms: tuple[Term, ...]
    minus_jaw: bool = False
    nominal: float = 0.3
    limits: str = ""


def _t(point: str, direction: str, fapu: str, weight: float = 1.0) -> Term:
    return Term(point, direction, fapu, weight)


def _pair(left_shape: str, right_shape: str, side: Callable[[str], tuple[Term, ...]], *, minus_jaw: bool = False,
          nominal: float = 0.3, limits: str = "") -> tuple[ShapeDef, ShapeDef]:
    """ARKit Left = the performer's right (``side("r")``), ARKit Right = the performer's left."""
    return (ShapeDef(left_shape, side("r"), minus_jaw, nominal, limits),
            ShapeDef(right_shape, side("l"), minus_jaw, nominal, limits))


# feature points by the performer's side: (mouth corner, upper lip side, lower lip side, cheek, cheekbone,
# nostril, upper eyelid, lower eyelid, inner brow, mid brow, outer brow, outward direction)
_SIDE = {
    "l": ("8.3", "8.5", "8.7", "5.1", "5.3", "9.1", "3.1", "3.3", "4.1", "4.3", "4.5", "left"),
    "r": ("8.4", "8.6", "8.8", "5.2", "5.4", "9.2", "3.2", "3.4", "4.2", "4.4", "4.6", "right"),
}
_INWARD = {"left": "right", "right": "left"}

_JAW_LIMIT = "Chin marker (2.1) rides on soft tissue: it moves with the jaw, not exactly as the jaw bone"
_LIP_LIMIT = "outer-lip markers (8.x) only: the inner lip contour and teeth are not seen"

SHAPE_TABLE: tuple[ShapeDef, ...] = (
    *_pair("eyeBlinkLeft", "eyeBlinkRight", (lambda s: (
        _t(_SIDE[s][6], "down", "IRISD0"), _t(_SIDE[s][7], "up", "IRISD0"))), nominal=0.8,
        limits="eyelid markers sit on the lid skin, above/below the lash line: a full blink moves them less "
               "than the lid margin"),
    *_pair("eyeSquintLeft", "eyeSquintRight", (lambda s: (_t(_SIDE[s][7], "up", "IRISD0"),)),
           nominal=0.3, limits="lower-lid marker only; a cheek raise lifts it too"),
    *_pair("eyeWideLeft", "eyeWideRight", (lambda s: (_t(_SIDE[s][6], "up", "IRISD0"),)),
           nominal=0.3, limits="upper-lid marker; a brow raise lifts it too"),
    ShapeDef("jawForward", (_t("2.1", "forward", "MNS0"),), nominal=600 / 1024, limits=_JAW_LIMIT),
    ShapeDef("jawLeft", (_t("2.1", "right", "MW0"),), nominal=0.25, limits=_JAW_LIMIT),
    ShapeDef("jawRight", (_t("2.1", "left", "MW0"),), nominal=0.25, limits=_JAW_LIMIT),
    ShapeDef("jawOpen", (_t("2.1", "down", "MNS0"),), nominal=1080 / 1024, limits=_JAW_LIMIT),
    ShapeDef("mouthClose", (_t("8.1", "down", "MNS0"), _t("8.2", "up", "MNS0")), minus_jaw=True, nominal=0.5,
             limits="the lip gap closing more than the jaw explains; " + _LIP_LIMIT),
    ShapeDef("mouthFunnel", (_t("8.1", "forward", "MNS0", 0.5), _t("8.2", "forward", "MNS0", 0.5)), nominal=0.4,
             limits="protrusion of the lip middles; funnel and pucker differ in the inner lip shape, which "
                    "outer-lip markers cannot see"),
    ShapeDef("mouthPucker", (_t("8.3", "right", "MW0", 0.5), _t("8.4", "left", "MW0", 0.5)), nominal=0.2,
             limits="narrowing of the mouth (corners move inward); see mouthFunnel"),
    ShapeDef("mouthLeft", (_t("8.3", "right", "MW0", 0.5), _t("8.4", "right", "MW0", 0.5)), nominal=0.2,
             limits="the mouth corners' common sideways shift (includes any jaw shift)"),
    ShapeDef("mouthRight", (_t("8.3", "left", "MW0", 0.5), _t("8.4", "left", "MW0", 0.5)), nominal=0.2,
             limits="as mouthLeft"),
    *_pair("mouthSmileLeft", "mouthSmileRight", (lambda s: (_t(_SIDE[s][0], "up", "MNS0"),)),
           nominal=600 / 1024, limits="corner raise (FAP 59/60); the corner's backward pull is mouthDimple"),
    *_pair("mouthFrownLeft", "mouthFrownRight", (lambda s: (_t(_SIDE[s][0], "down", "MNS0"),)),
           nominal=0.3, limits="corner lowering; jaw opening lowers the corners too"),
    *_pair("mouthDimpleLeft", "mouthDimpleRight", (lambda s: (_t(_SIDE[s][0], "back", "MNS0"),)),
           nominal=0.3, limits="corner pulled back; smiles do this as well"),
    *_pair("mouthStretchLeft", "mouthStretchRight", (lambda s: (_t(_SIDE[s][0], _SIDE[s][11], "MW0"),)),
           nominal=0.15, limits="corner moving outward (FAP 53/54)"),
    ShapeDef("mouthRollLower", (_t("8.2", "back", "MNS0"),), nominal=0.3,
             limits="the lower lip middle moving back; a roll turns the lip in, which one marker sees as a "
                    "backward move"),
    ShapeDef("mouthRollUpper", (_t("8.1", "back", "MNS0"),), nominal=0.3, limits="as mouthRollLower"),
    ShapeDef("mouthShrugLower", (_t("8.2", "up", "MNS0", 0.5), _t("2.10", "up", "MNS0", 0.5)), nominal=0.3,
             limits="lower lip and chin raised; the layout's chin point 2.10 may be a stand-in marker"),
    ShapeDef("mouthShrugUpper", (_t("8.1", "up", "MNS0"),), nominal=0.3, limits="upper lip middle raised"),
    *_pair("mouthPressLeft", "mouthPressRight", (lambda s: (
        _t(_SIDE[s][1], "down", "MNS0"), _t(_SIDE[s][2], "up", "MNS0"))), nominal=0.2,
        limits="the lip gap at the side closing below neutral (lips compressed); " + _LIP_LIMIT),
    *_pair("mouthLowerDownLeft", "mouthLowerDownRight", (lambda s: (_t(_SIDE[s][2], "down", "MNS0"),)),
           minus_jaw=True, nominal=0.3, limits="the lower lip side lowered more than the jaw explains"),
    *_pair("mouthUpperUpLeft", "mouthUpperUpRight", (lambda s: (_t(_SIDE[s][1], "up", "MNS0"),)),
           nominal=0.3, limits="upper lip side raised (FAP 55/56 negative)"),
    *_pair("browDownLeft", "browDownRight", (lambda s: (
        _t(_SIDE[s][9], "down", "ENS0", 0.5), _t(_SIDE[s][10], "down", "ENS0", 0.5))), nominal=0.15,
        limits="middle and outer brow lowered"),
    ShapeDef("browInnerUp", (_t("4.1", "up", "ENS0", 0.5), _t("4.2", "up", "ENS0", 0.5)), nominal=0.25,
             limits="both inner brows raised"),
    *_pair("browOuterUpLeft", "browOuterUpRight", (lambda s: (_t(_SIDE[s][10], "up", "ENS0"),)),
           nominal=0.25, limits="outer brow raised"),
    ShapeDef("cheekPuff", (_t("5.1", "left", "ES0", 0.5), _t("5.2", "right", "ES0", 0.5)), nominal=0.1,
             limits="both cheeks moving outward (FAP 39/40); a smile widens the cheeks a little too"),
    *_pair("cheekSquintLeft", "cheekSquintRight", (lambda s: (_t(_SIDE[s][4], "up", "ENS0"),)),
           nominal=0.15, limits="cheekbone raised (FAP 41/42)"),
    *_pair("noseSneerLeft", "noseSneerRight", (lambda s: (_t(_SIDE[s][5], "up", "ENS0"),)),
           nominal=0.1, limits="nostril (ala) raised"),
)

#: shapes no marker layout of the project can measure (no gaze tracking, no tongue marker)
UNMEASURABLE: Mapping[str, str] = MappingProxyType({
    **{s: "eye gaze: the markers do not see the eyeballs" for s in SHAPES if s.startswith("eyeLook")},
    "tongueOut": "no tongue marker",
})
if sorted([d.shape for d in SHAPE_TABLE] + list(UNMEASURABLE)) != sorted(SHAPES):  # pragma: no cover
    raise RuntimeError("SHAPE_TABLE and UNMEASURABLE must name each of the 52 shapes once")

#: a calibrated full scale is at least this fraction of the shape's nominal one
MIN_SCALE = 0.25
#: the full scale is this percentile of a take's raw measure
FULL_PERCENTILE = 99.5
#: the dead zone is this percentile of the raw measure over the neutral span
NEUTRAL_PERCENTILE = 99.0
#: the smallest dead zone (X0 fractions): keeps the neutral face at exactly 0 through float rounding
MIN_DEAD = 1e-9


class BlendshapeError(ValueError):
    """A tuning file or calibration that cannot be used."""


# ---- tuning (TOML) -----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Tuning:
    """Per-shape adjustment after calibration: ``w = clip(gain * w ** curve + offset, 0, 1)``."""

    gain: float = 1.0
    offset: float = 0.0
    curve: float = 1.0


def parse_tuning(data: Mapping[str, object], source: str = "<tuning>") -> dict[str, Tuning]:
    """``{shape: {gain, offset, curve}}`` (a parsed TOML table) -> tunings; unknown names/keys rejected.

    Raises:
        BlendshapeError: unknown shape or key, a value out of range (gain >= 0, -1 <= offset <= 1,
            curve > 0), or a tuned shape the markers cannot measure.
    """
    out: dict[str, Tuning] = {}
    for name, table in data.items():
        if name not in INDEX:
            raise BlendshapeError(f"{source}: unknown blendshape {name!r} (ARKit names, e.g. jawOpen)")
        if name in UNMEASURABLE:
            raise BlendshapeError(f"{source}: {name} cannot be tuned: {UNMEASURABLE[name]}")
        if not isinstance(table, dict):
            raise BlendshapeError(f"{source}: [{name}] must be a table of gain, offset, curve")
        unknown = sorted(set(table) - {"gain", "offset", "curve"})
        if unknown:
            raise BlendshapeError(f"{source}: [{name}] unknown key(s) {', '.join(unknown)} (gain, offset, curve)")
        vals: dict[str, float] = {}
        for key, value in table.items():
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise BlendshapeError(f"{source}: [{name}] {key} must be a number, got {value!r}")
            vals[key] = float(value)
        t = Tuning(**vals)
        if t.gain < 0 or not -1 <= t.offset <= 1 or t.curve <= 0:
            raise BlendshapeError(f"{source}: [{name}] needs gain >= 0, -1 <= offset <= 1, curve > 0")
        out[name] = t
    return out


def load_tuning(path: str | Path) -> dict[str, Tuning]:
    """Read a tuning file (``[jawOpen]`` ``gain = 1.2`` ...); see :func:`parse_tuning`."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FileNotFoundError(f"no such blendshape tuning file: {p}") from None
    except tomllib.TOMLDecodeError as exc:
        raise BlendshapeError(f"{p}: not valid TOML ({exc})") from None
    return parse_tuning(data, str(p))


# ---- raw measures ---------------------------------------------------------------------------------------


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


# ---- calibration ------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Calibration:
    """Dead zone and full scale per shape, raw-measure units; (52,) arrays, NaN for shapes not calibrated.

    Attributes:
        lo, hi: (52,) float64.
        source: where they came from (``take NAME``, ``training data``, ``model variance``).
    """

    lo: np.ndarray
    hi: np.ndarray
    source: str

    def __post_init__(self) -> None:
        lo = np.asarray(self.lo, dtype=np.float64).reshape(-1)
        hi = np.asarray(self.hi, dtype=np.float64).reshape(-1)
        if lo.shape != (N_SHAPES,) or hi.shape != (N_SHAPES,):
            raise BlendshapeError(f"a calibration holds {N_SHAPES} dead zones and full scales")
        both = np.isfinite(lo) & np.isfinite(hi)
        if (both & ~(hi > lo)).any() or (both & (lo < 0)).any():
            raise BlendshapeError("calibration needs 0 <= dead zone < full scale for every shape")
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)


def calibrate(meas: Measures, x_take: np.ndarray, x_neutral: np.ndarray, source: str) -> Calibration:
    """Dead zone from neutral frames, full scale from a range-of-motion take (or the training data).

    ``lo = max(p99 of r over e_neutral, MIN_DEAD)``; ``hi = max(p99.5 of r over e_take, lo + MIN_SCALE *
    nominal)``. A shape the take never moves gets the floor (noted in the log).

    Args:
        x_take: (n, K + D_o) inputs ``[e, o]`` of the take's usable frames (:func:`take_inputs`).
        x_neutral: (m, K + D_o) those of its neutral span (m >= 1).
    """
    r_take = meas.raw(np.asarray(x_take).reshape(-1, meas.W.shape[1]))
    r_neu = meas.raw(np.asarray(x_neutral).reshape(-1, meas.W.shape[1]))
    if r_take.shape[0] == 0 or r_neu.shape[0] == 0:
        raise BlendshapeError("calibration needs frames of the take and of its neutral span")
    lo = np.maximum(np.percentile(r_neu, NEUTRAL_PERCENTILE, axis=0), MIN_DEAD)
    reach = np.percentile(r_take, FULL_PERCENTILE, axis=0)
    floor = lo + MIN_SCALE * meas.nominal
    unreached = [s for s, a, f in zip(meas.shapes, reach, floor, strict=True) if not a > f]
    if unreached:
        log.info("%s: %d shape(s) barely move, full scale kept at %g x nominal: %s", source, len(unreached),
                 MIN_SCALE, ", ".join(unreached))
    return _full(meas, lo, np.maximum(reach, floor), source)


def _full(meas: Measures, lo: np.ndarray, hi: np.ndarray, source: str) -> Calibration:
    full_lo = np.full(N_SHAPES, np.nan)
    full_hi = np.full(N_SHAPES, np.nan)
    idx = [INDEX[s] for s in meas.shapes]
    full_lo[idx] = lo
    full_hi[idx] = hi
    return Calibration(full_lo, full_hi, source)


def variance_calibration(meas: Measures, eigenvalues: np.ndarray) -> Calibration:
    """A fallback for models saved without a calibration: the raw measures' spread under the model.

    Over the training data ``e`` has mean 0 and variances ``eigenvalues``, so the space part of ``r`` has
    mean ``-W e_n`` and variance ``sum W^2 lambda``; the full scale is that Gaussian's 99th percentile
    (mean + 2.326 sd, at least the floor of :func:`calibrate`) and the dead zone 2 % of it. The model holds
    no variance of the markers outside the space: a shape reading them gets at least its nominal full
    scale. An approximation (the real distribution is not Gaussian): :func:`build` warns when it is used.
    """
    lam = np.asarray(eigenvalues, dtype=np.float64)
    k = meas.k
    w_space = meas.W[:, :k]
    mean = -(w_space @ meas.e_n)
    sd = np.sqrt((w_space**2) @ lam)
    outside = (meas.W[:, k:] != 0).any(axis=1)
    hi = np.maximum(mean + 2.326 * sd, np.where(outside, 1.0, MIN_SCALE) * meas.nominal)
    lo = np.maximum(0.02 * hi, MIN_DEAD)
    return _full(meas, lo, hi, "model variance (approximate)")


# the calibration in a model file: model extras (see Model.with_extras)
_X_LO, _X_HI, _X_SOURCE = "blendshape_lo", "blendshape_hi", "blendshape_source"


def stored_calibration(model: Model) -> Calibration | None:
    """The calibration saved in the model (``calibrate`` or ``train``), or None."""
    x = model.extras
    if _X_LO not in x or _X_HI not in x:
        return None
    source = str(x[_X_SOURCE]) if _X_SOURCE in x else "model file"
    return Calibration(x[_X_LO], x[_X_HI], source)


def with_calibration(model: Model, cal: Calibration) -> Model:
    """A copy of the model carrying ``cal`` (saved with it)."""
    return model.with_extras(**{_X_LO: cal.lo, _X_HI: cal.hi, _X_SOURCE: np.array(cal.source, dtype=np.str_)})


def take_inputs(model: Model, rec: Recording, *, max_frames: int = 200_000) -> np.ndarray:
    """(n, K + D_o) inputs ``[e, o]`` of a take's frames with a head fit and every space marker.

    The take is converted to the model's units and stabilised against the model's neutral head; ``e`` is
    the projection of the space markers, ``o`` the displacements of the other face markers from the neutral
    face (0 where one is missing, as in the pipeline). At most ``max_frames`` frames are used (an even
    stride), which is plenty for percentiles.
    """
    from ..stabilise import stabilise_batch

    r = rec.converted(model.units)
    pos = r.positions[:, r.indices(model.labels)]
    step = max(1, -(-pos.shape[0] // max_frames))
    pos = pos[::step]
    nh = model.n_head
    k, ds = model.space.k, model.space.dim
    n_o = model.neutral[model.n_space :].reshape(-1)
    out = []
    for s in range(0, pos.shape[0], 16384):
        face, _, ok = stabilise_batch(pos[s : s + 16384, :nh], pos[s : s + 16384, nh:], model.head_neutral)
        d = face.reshape(face.shape[0], -1)
        good = ok & np.isfinite(d[:, :ds]).all(axis=1)
        x = np.empty((int(good.sum()), k + d.shape[1] - ds))
        x[:, :k] = model.space.project(d[good, :ds])
        x[:, k:] = np.nan_to_num(d[good, ds:] - n_o, nan=0.0)
        out.append(x)
    return np.concatenate(out) if out else np.zeros((0, k + 3 * model.n_face - ds))


def neutral_span_inputs(model: Model, rec: Recording, span: tuple[float, float] | None = None) -> np.ndarray:
    """(m, K + D_o) inputs of the take's neutral span: ``span`` seconds, else its stillest 0.5 s."""
    from ..neutral import span_frames, stillest_span

    r = rec.converted(model.units)
    if span is not None:
        idx = span_frames(r.times, span)
        start, stop = int(idx[0]), int(idx[-1]) + 1
    else:
        pos = r.positions[:, r.indices(model.labels)]
        start, stop = stillest_span(pos[:, model.n_head :], pos[:, : model.n_head], r.rate)
    return take_inputs(model, r.slice(start, stop))


def calibrate_take(model: Model, rec: Recording, span: tuple[float, float] | None = None,
                   source: str | None = None) -> Calibration:
    """:func:`calibrate` on a range-of-motion take (its neutral span: ``span`` or the stillest 0.5 s)."""
    meas = measures(model)
    return calibrate(meas, take_inputs(model, rec), neutral_span_inputs(model, rec, span),
                     source or f"take {rec.name or 'recording'}")


def calibrate_training(model: Model, recordings: Sequence[Recording], span: tuple[float, float]) -> Calibration:
    """The calibration ``train`` stores: full scales from the training frames' percentiles, dead zones from
    the neutral span (``span`` seconds of the first recording)."""
    x_train = np.concatenate([take_inputs(model, r) for r in recordings])
    return calibrate(measures(model), x_train, neutral_span_inputs(model, recordings[0], span),
                     "training data")


# ---- the per-frame map ------------------------------------------------------------------------------------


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
        cal = _complete(meas, cal, model.space.eigenvalues)
    return BlendshapeMap(meas, cal, dict(tuning or {}))


def _complete(meas: Measures, cal: Calibration, eigenvalues: np.ndarray) -> Calibration:
    """``cal`` with the measured shapes it lacks (a calibration stored before those shapes were measured,
    e.g. the eye, brow and nose shapes of a model calibrated when they needed the viseme space) taken from
    :func:`variance_calibration`, with a warning; ``cal`` itself when it covers them all."""
    idx = np.array([INDEX[s] for s in meas.shapes], dtype=np.int64)
    gap = idx[~(np.isfinite(cal.lo[idx]) & np.isfinite(cal.hi[idx]))]
    if gap.size == 0:
        return cal
    log.warning("the blendshape calibration (%s) lacks %s: their full scales estimated from the model "
                "(run `visemespace calibrate TAKE --model M`, or train again)", cal.source,
                ", ".join(SHAPES[i] for i in gap.tolist()))
    fallback = variance_calibration(meas, eigenvalues)
    lo, hi = cal.lo.copy(), cal.hi.copy()
    lo[gap], hi[gap] = fallback.lo[gap], fallback.hi[gap]
    return Calibration(lo, hi, cal.source)
