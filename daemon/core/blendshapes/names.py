"""ARKit's 52 blendshape names and their order: the vocabulary every output and the map share.

The order is Unreal's ``EARFaceBlendShape`` (the Live Link Face packet's order, also that of the VMC, LSL
and ZeroMQ outputs); the spelling is ARKit's lowerCamelCase, :func:`unreal_name` gives Unreal's.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from types import MappingProxyType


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
