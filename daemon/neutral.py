"""The neutral face: a robust average over a span the user names, or the stillest span of the take.

The neutral face is the reference of everything downstream: the head pose is measured relative to the neutral
head markers, FAPs are displacements from the neutral face markers, and FAPUs are its distances.
"""

from __future__ import annotations

import numpy as np


class NeutralError(ValueError):
    """A neutral span that cannot be used."""


def parse_span(text: str) -> tuple[float, float]:
    """``"START:END"`` seconds -> (start, end); ``NeutralError`` for anything else."""
    parts = text.split(":")
    if len(parts) != 2:
        raise NeutralError(f"--neutral must be START:END in seconds, got {text!r}")
    try:
        start, end = float(parts[0]), float(parts[1])
    except ValueError:
        raise NeutralError(f"--neutral must be START:END in seconds, got {text!r}") from None
    if not (np.isfinite(start) and np.isfinite(end)) or not end > start or start < 0:
        raise NeutralError(f"--neutral span {text!r} must have 0 <= START < END")
    return start, end


def span_frames(times: np.ndarray, span: tuple[float, float]) -> np.ndarray:
    """Indices of the frames with ``start <= t < end`` (``NeutralError`` when there are none)."""
    t = np.asarray(times, dtype=np.float64)
    idx = np.flatnonzero((t >= span[0]) & (t < span[1]))
    if idx.size == 0:
        raise NeutralError(
            f"--neutral {span[0]:g}:{span[1]:g} holds no frame (the take runs {t[0]:.3f} to {t[-1]:.3f} s)"
            if t.size
            else "the take has no frames"
        )
    return idx


def stillest_span(
    face: np.ndarray, head: np.ndarray, rate: float, window: float = 0.5, still_fraction: float = 0.1
) -> tuple[int, int]:
    """Frames ``[start, stop)`` of a ``window``-second span where the face is still and at rest.

    Speed is the mean over face markers of the frame-to-frame displacement, measured relative to the head
    markers' centroid (so a head translation is not taken for face motion). Frames with gaps count as moving.
    A performer also holds poses still (a jaw held open), so among the stillest ``still_fraction`` of the
    windows the one whose mean face is closest to the take's median face (the pose the face returns to
    most) wins.

    Args:
        face: (n, n_face, 3) raw face markers; head: (n, n_head, 3) raw head markers; rate: frames/s.
    Returns:
        (start, stop) frame indices.
    """
    n = face.shape[0]
    w = max(2, int(round(window * rate)))
    if n < 2:
        raise NeutralError("the take is too short to find a neutral face")
    if n <= w:
        return 0, n
    rel = face - np.nanmean(head, axis=1)[:, None, :]
    step = np.linalg.norm(np.diff(rel, axis=0), axis=2).mean(axis=1)  # (n-1,)
    step = np.where(np.isfinite(step), step, np.inf)
    cs = np.concatenate([[0.0], np.cumsum(np.where(np.isfinite(step), step, 1e300))])
    sums = cs[w - 1 :] - cs[: -(w - 1)]  # window of w frames = w-1 steps
    if not sums.min() < 1e299:
        raise NeutralError("no span of the take is free of gaps: give --neutral START:END")
    thr = np.quantile(sums[sums < 1e299], still_fraction)
    typical = np.nanmedian(rel, axis=0)
    dist = np.linalg.norm(rel - typical, axis=2).mean(axis=1)  # (n,)
    dist = np.where(np.isfinite(dist), dist, 1e300)
    cd = np.concatenate([[0.0], np.cumsum(dist)])
    wdist = cd[w:] - cd[:-w]  # (n - w + 1,) windows of w frames
    score = np.where(sums <= thr, wdist[: sums.shape[0]], np.inf)
    start = int(np.argmin(score))
    return start, start + w


def robust_average(frames: np.ndarray, labels: tuple[str, ...] | None = None) -> np.ndarray:
    """Per-coordinate median over frames, ignoring NaN: (n, m, 3) -> (m, 3); ``labels`` name the markers."""
    f = np.asarray(frames, dtype=np.float64)
    valid = np.isfinite(f).all(axis=2)
    missing = ~valid.any(axis=0)
    if missing.any():
        idx = np.flatnonzero(missing).tolist()
        names = [labels[i] for i in idx] if labels else [str(i) for i in idx]
        raise NeutralError(f"marker(s) {', '.join(names)} missing in the whole neutral span")
    out: np.ndarray = np.nanmedian(f, axis=0)
    return out
