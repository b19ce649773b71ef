"""Trajectories through viseme key-frames: linear, smooth (eased), dominance-blended (Cohen–Massaro).

Pure functions on arrays. A timed phoneme sequence becomes S targets: centres ``c`` (S,) in seconds,
strictly increasing, and key-frames ``keys`` (S, K) (the viseme-space coordinates of each segment's viseme).
A trajectory is sampled at frame times ``t`` (T,) and returned as (T, K).

- :func:`linear`: piecewise-linear between successive centres, held before the first and after the last.
- :func:`smooth`: the same path with a smoothstep ease ``3u² − 2u³`` between centres: C¹, zero velocity at
  every key-frame, so each key-frame is hit exactly at its phoneme centre.
- :func:`dominance`: Cohen & Massaro (1993) coarticulation: every segment s has a dominance function
  ``D_s(t) = α_s · exp(−θ_s |t − c_s|^c)`` with θ the anticipatory rate before the centre and the carry-over
  rate after it; the trajectory is the dominance-weighted mean of the targets,
  ``e(t) = Σ_s D_s(t) k_s / Σ_s D_s(t)``. Strong, narrow dominance (bilabials, labiodentals) lets a segment
  reach its target whatever its neighbours; weak, broad dominance (vowels, velars) lets it be shaped by them.
  Weights are computed in the log domain, so segments far apart never underflow to 0/0.
- :func:`catmull_rom`: the marker-space baseline: a cubic Hermite spline per coordinate through points at the
  centres (Catmull–Rom tangents for non-uniform knots).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

METHODS = ("linear", "smooth", "dominance")


class TransitionError(ValueError):
    """Inputs a trajectory cannot be built from."""


@dataclass(frozen=True)
class Dominance:
    """Cohen–Massaro parameters of one viseme class: magnitude α, rates θ in 1/s (before, after)."""

    alpha: float
    theta_anticipatory: float
    theta_carryover: float


#: dominance per viseme 0..14: bilabials/labiodentals strong and narrow, rounded vowels anticipated early,
#: vowels and velars weak and broad, silence broad so a pause relaxes to neutral
DEFAULT_DOMINANCE: tuple[Dominance, ...] = (
    Dominance(1.0, 8.0, 8.0),     # 0 neutral / silence
    Dominance(12.0, 25.0, 25.0),  # 1 p b m: lips must close
    Dominance(6.0, 22.0, 22.0),   # 2 f v: lower lip to upper teeth
    Dominance(0.6, 18.0, 18.0),   # 3 T D
    Dominance(0.4, 18.0, 18.0),   # 4 t d
    Dominance(0.3, 15.0, 15.0),   # 5 k g
    Dominance(0.8, 15.0, 15.0),   # 6 tS dZ S: rounded, protruded
    Dominance(0.5, 18.0, 18.0),   # 7 s z
    Dominance(0.35, 18.0, 18.0),  # 8 n l
    Dominance(0.5, 15.0, 15.0),   # 9 r
    Dominance(1.0, 8.0, 10.0),    # 10 A:
    Dominance(1.0, 8.0, 10.0),    # 11 e
    Dominance(1.0, 8.0, 10.0),    # 12 I
    Dominance(1.2, 6.0, 10.0),    # 13 Q: anticipatory rounding
    Dominance(1.2, 6.0, 10.0),    # 14 U
)


def _check(times: np.ndarray, centres: np.ndarray,
           keys: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = np.asarray(times, dtype=np.float64).reshape(-1)
    c = np.asarray(centres, dtype=np.float64).reshape(-1)
    k = np.asarray(keys, dtype=np.float64)
    if k.ndim != 2 or k.shape[0] != c.shape[0]:
        raise TransitionError(f"keys must be (S, K) with S = {c.shape[0]} centres, got {k.shape}")
    if c.shape[0] == 0:
        raise TransitionError("no key-frames to interpolate")
    if not np.all(np.isfinite(c)) or not np.all(np.isfinite(k)):
        raise TransitionError("centres and key-frames must be finite")
    if np.any(np.diff(c) <= 0):
        # coincident centres (overlapping labels): keep the order, spread them by a microsecond
        c = np.maximum.accumulate(c) + 1e-6 * np.arange(c.shape[0])
    return t, c, k


def frame_times(duration: float, rate: float, start: float = 0.0) -> np.ndarray:
    """Frame times (T,) = start + n / rate for n = 0 .. round(duration · rate) (both ends included)."""
    if not rate > 0:
        raise TransitionError(f"frame rate must be positive, got {rate}")
    n = int(round(max(duration, 0.0) * rate)) + 1
    return start + np.arange(n, dtype=np.float64) / rate


def linear(times: np.ndarray, centres: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """Piecewise-linear path (T, K) through ``keys`` (S, K) at ``centres`` (S,), held outside them."""
    t, c, k = _check(times, centres, keys)
    return np.stack([np.interp(t, c, k[:, j]) for j in range(k.shape[1])], axis=1)


def _bracket(t: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index i (T,) of the segment [c_i, c_{i+1}] holding each t, and the fraction u (T,) in [0, 1]."""
    if c.shape[0] == 1:
        return np.zeros(t.shape, np.intp), np.zeros(t.shape)
    i = np.clip(np.searchsorted(c, t, side="right") - 1, 0, c.shape[0] - 2)
    u = np.clip((t - c[i]) / (c[i + 1] - c[i]), 0.0, 1.0)
    return i, u


def smooth(times: np.ndarray, centres: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """Smoothstep-eased path (T, K): C¹, hits each key-frame at its centre with zero velocity."""
    t, c, k = _check(times, centres, keys)
    if c.shape[0] == 1:
        return np.repeat(k, t.shape[0], axis=0)
    i, u = _bracket(t, c)
    w = u * u * (3.0 - 2.0 * u)
    return k[i] + w[:, None] * (k[i + 1] - k[i])


def dominance_parameters(visemes: Sequence[int], table: Sequence[Dominance] = DEFAULT_DOMINANCE
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(alpha, theta_anticipatory, theta_carryover), each (S,), for viseme numbers ``visemes`` (S,)."""
    rows = [table[int(v)] for v in visemes]
    return (np.array([r.alpha for r in rows]), np.array([r.theta_anticipatory for r in rows]),
            np.array([r.theta_carryover for r in rows]))


def dominance_weights(times: np.ndarray, centres: np.ndarray, alpha: np.ndarray, theta_ant: np.ndarray,
                      theta_car: np.ndarray, exponent: float = 1.0) -> np.ndarray:
    """Normalised dominance weights (T, S): row t sums to 1."""
    t = np.asarray(times, dtype=np.float64).reshape(-1, 1)
    c = np.asarray(centres, dtype=np.float64).reshape(1, -1)
    tau = t - c
    theta = np.where(tau < 0, np.asarray(theta_ant)[None, :], np.asarray(theta_car)[None, :])
    logd = np.log(np.asarray(alpha, dtype=np.float64))[None, :] - theta * np.abs(tau) ** exponent
    logd -= logd.max(axis=1, keepdims=True)
    w = np.exp(logd)
    w /= w.sum(axis=1, keepdims=True)
    return w


def dominance(times: np.ndarray, centres: np.ndarray, keys: np.ndarray, visemes: Sequence[int] | None = None,
              *, alpha: np.ndarray | None = None, theta_ant: np.ndarray | None = None,
              theta_car: np.ndarray | None = None, exponent: float = 1.0,
              table: Sequence[Dominance] = DEFAULT_DOMINANCE) -> np.ndarray:
    """Cohen–Massaro blend (T, K) of ``keys`` (S, K); parameters from ``visemes`` (S,) or as (S,) arrays."""
    t, c, k = _check(times, centres, keys)
    if alpha is None or theta_ant is None or theta_car is None:
        if visemes is None:
            raise TransitionError("dominance needs the segments' visemes or explicit alpha/theta arrays")
        a, ta, tc = dominance_parameters(visemes, table)
        alpha = a if alpha is None else alpha
        theta_ant = ta if theta_ant is None else theta_ant
        theta_car = tc if theta_car is None else theta_car
    if not (np.all(np.asarray(alpha) > 0) and np.all(np.asarray(theta_ant) >= 0)
            and np.all(np.asarray(theta_car) >= 0)):
        raise TransitionError("dominance magnitudes must be > 0 and rates >= 0")
    return dominance_weights(t, c, alpha, theta_ant, theta_car, exponent) @ k


def catmull_rom(times: np.ndarray, centres: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Cubic Hermite spline (T, M) through ``points`` (S, M) at ``centres`` (S,), Catmull–Rom tangents.

    Tangents ``m_i = (p_{i+1} − p_{i−1}) / (c_{i+1} − c_{i−1})`` (one-sided at the ends); held outside.
    """
    t, c, p = _check(times, centres, points)
    s = c.shape[0]
    if s == 1:
        return np.repeat(p, t.shape[0], axis=0)
    m = np.empty_like(p)
    m[1:-1] = (p[2:] - p[:-2]) / (c[2:] - c[:-2])[:, None]
    m[0] = (p[1] - p[0]) / (c[1] - c[0])
    m[-1] = (p[-1] - p[-2]) / (c[-1] - c[-2])
    i, u = _bracket(t, c)
    h = (c[i + 1] - c[i])[:, None]
    u = u[:, None]
    h00, h10 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u
    h01, h11 = -2 * u**3 + 3 * u**2, u**3 - u**2
    return h00 * p[i] + h10 * h * m[i] + h01 * p[i + 1] + h11 * h * m[i + 1]


def trajectory(method: str, times: np.ndarray, centres: np.ndarray, visemes: Sequence[int],
               viseme_keys: np.ndarray) -> np.ndarray:
    """Path (T, K) for ``visemes`` (S,) at ``centres`` (S,) through ``viseme_keys`` (15, K)."""
    vk = np.asarray(viseme_keys, dtype=np.float64)
    v = np.asarray(visemes, dtype=np.intp)
    if vk.ndim != 2 or vk.shape[0] < int(v.max(initial=0)) + 1:
        raise TransitionError(f"viseme key-frames must be (15, K), got {vk.shape}")
    keys = vk[v]
    if method == "linear":
        return linear(times, centres, keys)
    if method == "smooth":
        return smooth(times, centres, keys)
    if method == "dominance":
        return dominance(times, centres, keys, [int(x) for x in v])
    raise TransitionError(f"unknown transition method {method!r} (expected one of {', '.join(METHODS)})")


# --- smoothness figures -----------------------------------------------------------------------------
def rms_jerk(tracks: np.ndarray, rate: float) -> float:
    """RMS over frames and channels of the third time derivative of ``tracks`` (T, M), units/s³."""
    x = np.asarray(tracks, dtype=np.float64)
    if x.shape[0] < 4:
        return 0.0
    j = np.diff(x, n=3, axis=0) * rate**3
    return float(np.sqrt(np.mean(j * j)))


def max_step(tracks: np.ndarray) -> float:
    """Largest frame-to-frame change (Euclidean over channels) of ``tracks`` (T, M)."""
    x = np.asarray(tracks, dtype=np.float64)
    if x.shape[0] < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(x, axis=0), axis=1).max())
