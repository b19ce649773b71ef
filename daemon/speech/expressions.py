"""Facial expressions as offsets in the viseme space, added to a speech trajectory with an envelope.

An expression is a vector ``x`` (K,): the displacement, in viseme-space coordinates, from the neutral face to
the expression at full intensity. Sources:

- a span of a recording (:func:`expression_from_span`): median of the span's coordinates minus the neutral
  face's (e.g. the smile in AnimFace ``CheeksMoCap.csv``, projected with a model trained on that data);
- FAP targets (:func:`expression_from_faps`), solved like the viseme key-frames (MAP point of the space);
  :data:`AUTHORED_EXPRESSIONS` holds the six MPEG-4 FAP 2 expressions for the lip, jaw and cheek FAPs.

Stored with the model as ``expression_<name>`` extras. Applied as ``e(t) + w(t) · x`` where the envelope
``w(t)`` rises with a smoothstep over ``attack`` seconds from ``start``, holds ``intensity`` and falls over
``release`` seconds to ``end`` (:func:`envelope`). Intensities are fractions 0–1, or FAP 2 style integers
0–63 (``NAME:40`` = 40/63): a value above 1 is read as the 0–63 scale.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from .keyframes import author_keyframe, neutral_coordinates

PREFIX = "expression_"
FAP2_MAX = 63

#: FAP 2 expression number -> name (0 neutral)
FAP2_EXPRESSIONS = ("neutral", "joy", "sadness", "anger", "fear", "disgust", "surprise")
ALIASES = {"smile": "joy", "happy": "joy", "sad": "sadness", "angry": "anger", "surprised": "surprise"}

#: authored expressions: FAP number -> target (FAP units) for the lip, jaw and cheek FAPs
AUTHORED_EXPRESSIONS: dict[str, dict[int, float]] = {
    "joy": {53: 110, 54: 110, 6: 110, 7: 110, 59: 150, 60: 150, 12: 150, 13: 150, 41: 120, 42: 120,
            51: -30, 4: -30},
    "sadness": {59: -110, 60: -110, 12: -110, 13: -110, 53: -30, 54: -30, 52: 60, 5: 60},
    "anger": {51: 50, 52: 50, 4: 50, 5: 50, 53: -50, 54: -50, 16: -40, 17: -40},
    "fear": {53: 120, 54: 120, 6: 120, 7: 120, 52: -90, 5: -90, 3: 90},
    "disgust": {51: -120, 4: -120, 55: -140, 56: -140, 59: -40, 60: -40, 41: 60, 42: 60},
    "surprise": {3: 350, 52: -300, 5: -300, 51: -60, 4: -60, 53: -50, 54: -50},
}  # fmt: skip


class ExpressionError(ValueError):
    """An unknown expression or a bad intensity / span."""


@dataclass(frozen=True, eq=False)
class Expression:
    """A named offset ``vector`` (K,) in the viseme space (full intensity)."""

    name: str
    vector: np.ndarray


def canonical(name: str) -> str:
    """Lower-case name; an alias (smile, happy, sad, …) becomes its FAP 2 expression name."""
    n = name.strip().lower()
    return ALIASES.get(n, n)


def lookup(known: Mapping[str, Expression], name: str) -> Expression | None:
    """``name`` as stored (e.g. a recorded ``smile``), else through its alias (``smile`` → ``joy``)."""
    n = name.strip().lower()
    return known.get(n) or known.get(canonical(n))


def parse_intensity(text: str) -> float:
    """``0.6`` → 0.6; ``40`` (FAP 2 scale 0–63) → 40/63. Raises ExpressionError outside 0–63."""
    try:
        x = float(text)
    except ValueError:
        raise ExpressionError(f"expression intensity {text!r} is not a number (0-1, or 0-63)") from None
    if not 0.0 <= x <= FAP2_MAX:
        raise ExpressionError(f"expression intensity {text} is outside 0-1 (or the FAP 2 scale 0-63)")
    return x / FAP2_MAX if x > 1.0 else x


_SPEC = re.compile(r"^\s*([A-Za-z_][\w-]*)\s*(?::\s*([^:@]+?))?\s*(?:@\s*([^:]+?))?\s*$")


def parse_spec(spec: str) -> tuple[str, float, tuple[float, float] | None]:
    """``NAME[:INTENSITY][@START-END]`` → (name, intensity 0–1, (start, end) seconds or None)."""
    m = _SPEC.match(spec)
    if not m:
        raise ExpressionError(f"bad expression {spec!r}: expected NAME[:INTENSITY][@START-END], e.g. joy:0.6")
    name, inten, span = m.groups()
    intensity = parse_intensity(inten) if inten else 1.0
    name = name.lower()
    window = None
    if span:
        parts = span.split("-")
        try:
            a, b = float(parts[0]), float(parts[1])
        except (ValueError, IndexError):
            raise ExpressionError(f"bad expression span {span!r}: expected START-END in seconds") from None
        if b <= a:
            raise ExpressionError(f"expression span {span!r} ends before it starts")
        window = (a, b)
    return name, intensity, window


def expression_from_span(pcs: np.ndarray, times: np.ndarray, start: float, end: float, e0: np.ndarray,
                         name: str) -> Expression:
    """Median viseme-space point of frames ``start <= t < end`` minus the neutral point ``e0`` (K,)."""
    x = np.asarray(pcs, dtype=np.float64)
    t = np.asarray(times, dtype=np.float64)
    sel = (t >= start) & (t < end) & np.all(np.isfinite(x), axis=1)
    if not sel.any():
        raise ExpressionError(f"no usable frame between {start} s and {end} s")
    return Expression(name.lower(), np.median(x[sel], axis=0) - np.asarray(e0, dtype=np.float64))


def expression_from_faps(model: Any, name: str, targets: Mapping[int, float], *, lam: float = 100.0
                         ) -> Expression:
    """Expression from FAP targets: MAP point of the model's space minus its neutral point."""
    fm = model.fap_map
    e0 = neutral_coordinates(model)
    tv = {n: v for n, v in targets.items() if n in set(fm.numbers)}
    if not tv:
        raise ExpressionError(f"expression {name!r}: none of its FAPs is produced by this model")
    e = author_keyframe(fm.A, fm.b, fm.numbers, tv, model.space.eigenvalues, e0, lam=lam)
    return Expression(canonical(name), e - e0)


def model_expressions(model: Any) -> dict[str, Expression]:
    """Expressions stored with the model (``expression_<name>`` extras) over the authored defaults."""
    k = int(np.asarray(model.space.eigenvalues).shape[0])
    out = {name: expression_from_faps(model, name, t) for name, t in AUTHORED_EXPRESSIONS.items()}
    for key, arr in model.extras.items():
        if key.startswith(PREFIX):
            v = np.asarray(arr, dtype=np.float64).reshape(-1)
            if v.shape == (k,):
                out[key[len(PREFIX):]] = Expression(key[len(PREFIX):], v)
    return out


def envelope(times: np.ndarray, start: float, end: float, *, attack: float = 0.3, release: float = 0.3,
             intensity: float = 1.0) -> np.ndarray:
    """Attack/sustain/release weights (T,): 0 before ``start``, smoothstep up over ``attack``, ``intensity``,
    smoothstep down over ``release`` to 0 at ``end``. Ramps shrink to fit a short span."""
    t = np.asarray(times, dtype=np.float64)
    span = max(end - start, 0.0)
    a = min(max(attack, 0.0), 0.5 * span)
    r = min(max(release, 0.0), 0.5 * span)

    def ramp(u: np.ndarray) -> np.ndarray:
        u = np.clip(u, 0.0, 1.0)
        return u * u * (3.0 - 2.0 * u)

    up = ramp((t - start) / a) if a > 0 else (t >= start).astype(np.float64)
    down = ramp((end - t) / r) if r > 0 else (t <= end).astype(np.float64)
    return intensity * np.minimum(up, down) * ((t >= start) & (t <= end))


def apply(pcs: np.ndarray, expression: Expression, weights: np.ndarray) -> np.ndarray:
    """``pcs`` (T, K) plus ``weights`` (T,) times the expression vector (K,)."""
    x = np.asarray(pcs, dtype=np.float64)
    if expression.vector.shape != (x.shape[1],):
        raise ExpressionError(f"expression {expression.name!r} has {expression.vector.shape[0]} coordinates, "
                              f"the trajectory {x.shape[1]}")
    return x + np.asarray(weights, dtype=np.float64)[:, None] * expression.vector[None, :]
