"""Which feature-point displacements measure each ARKit shape: the table behind ``docs/blendshapes.md``.

Each measurable shape is a weighted sum of :class:`Term` s (a feature point's displacement from the neutral
face along an MPEG-4 direction, divided by a FAPU distance X0), with its nominal full scale and what limits
it; the shapes no marker can see are in :data:`UNMEASURABLE`. Pure data: which of these a model can measure
is decided in :mod:`.raw_measures`.

"Left"/"Right" follow Apple's definition: ARKit computes the shapes on the captured (unmirrored) camera image
and names a side by where it appears in that image, so ``eyeBlinkLeft`` is the performer's *right* eye
(MPEG-4 points x.2/x.4/x.6, the face's own right). Movements sideways are mirrored the same way:
``jawLeft`` moves the jaw toward the performer's right.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from types import MappingProxyType

from .names import SHAPES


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
            (:data:`.calibration.MIN_SCALE` of it) so that a shape a take never exercises cannot saturate on noise.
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
