"""Head stabilisation: the rigid motion of the head markers, removed from the face markers.

Each frame the valid head markers ``a_i`` (recording coordinates) are fitted to the same markers of the
neutral pose ``b_i`` (already in MPEG-4 face axes, origin at the neutral head centroid) by the rotation ``R``
and translation ``t`` minimising ``sum |R a_i + t - b_i|^2``; the face markers then go through the same
``x -> R x + t``. ``R`` is always a proper rotation: a reflected marker set gives the best rotation, not a
mirror.

Three solvers, one answer (to ~1e-12):
- :func:`fit_rigid`: Horn's quaternion method in the QCP form, in scalar Python floats (~5 us): the 4x4
  key matrix, its largest eigenvalue by Newton on the characteristic polynomial, the eigenvector from the
  adjugate. This is the per-frame solver of the pipeline.
- :func:`kabsch_svd`: the textbook numpy SVD with the determinant fix (the reference).
- :func:`fit_rigid_batch`: the SVD version vectorised over frames, with per-frame marker masks (training).

Degenerate input (fewer than 3 markers, coincident or collinear markers) leaves the rotation about the
line undetermined; every solver flags it instead of returning a rotation.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

#: a marker set whose scatter has second invariant below this fraction of trace^2 is collinear
DEGENERATE_TOL = 1e-7


class StabiliseError(ValueError):
    """Head markers that cannot define a head pose, or axes that cannot be built."""


def centre_target(
    dst: Sequence[Sequence[float]],
) -> tuple[list[list[float]], tuple[float, float, float], float]:
    """Target points prepared for :func:`fit_rigid_centred`: (centred points, centroid, sum of squares)."""
    m = len(dst)
    bx = sum(p[0] for p in dst) / m
    by = sum(p[1] for p in dst) / m
    bz = sum(p[2] for p in dst) / m
    dc = [[p[0] - bx, p[1] - by, p[2] - bz] for p in dst]
    gb = sum(u * u + v * v + w * w for u, v, w in dc)
    return dc, (bx, by, bz), gb


def fit_rigid(
    src: Sequence[Sequence[float]], dst: Sequence[Sequence[float]]
) -> tuple[tuple[float, ...], tuple[float, float, float], float] | None:
    """Best rotation and translation taking ``src`` onto ``dst``, in scalar Python.

    Args:
        src: m >= 3 points (x, y, z), the moving markers.
        dst: the m matching target points.
    Returns:
        ``(R, t, rms)`` with ``R`` 9 floats row-major, ``t`` 3 floats, ``rms`` the fit's RMS distance, so
        ``R @ src_i + t ~ dst_i``; or None when ``src`` is degenerate (fewer than 3, coincident, collinear)
        or holds NaN.
    """
    if len(src) < 3 or len(src) != len(dst):
        return None
    dc, (bx, by, bz), gb = centre_target(dst)
    return fit_rigid_centred(src, dc, bx, by, bz, gb)


def fit_rigid_centred(
    src: Sequence[Sequence[float]],
    dc: Sequence[Sequence[float]],
    bx: float,
    by: float,
    bz: float,
    gb: float,
) -> tuple[tuple[float, ...], tuple[float, float, float], float] | None:
    """:func:`fit_rigid` with the target already centred (``dc``, centroid ``b``, ``gb`` = sum |dc_i|^2).

    One pass over the points: because the centred targets sum to zero, the correlation matrix is
    ``sum a_i dc_i^T`` without centring ``a``; the scatter of ``a`` is corrected by its centroid.
    """
    m = len(src)
    if m < 3:
        return None
    ax = ay = az = 0.0
    sxx = sxy = sxz = syx = syy = syz = szx = szy = szz = 0.0
    pxx = pxy = pxz = pyy = pyz = pzz = 0.0
    for (x, y, z), (u, v, w) in zip(src, dc):  # noqa: B905 (lengths checked by the callers)
        ax += x
        ay += y
        az += z
        sxx += x * u
        sxy += x * v
        sxz += x * w
        syx += y * u
        syy += y * v
        syz += y * w
        szx += z * u
        szy += z * v
        szz += z * w
        pxx += x * x
        pxy += x * y
        pxz += x * z
        pyy += y * y
        pyz += y * z
        pzz += z * z
    inv = 1.0 / m
    ax *= inv
    ay *= inv
    az *= inv
    pxx -= m * ax * ax
    pyy -= m * ay * ay
    pzz -= m * az * az
    pxy -= m * ax * ay
    pxz -= m * ax * az
    pyz -= m * ay * az
    ga = pxx + pyy + pzz
    i2 = pxx * pyy - pxy * pxy + pxx * pzz - pxz * pxz + pyy * pzz - pyz * pyz
    if not ga > 1e-300 or not i2 > DEGENERATE_TOL * ga * ga:
        return None  # coincident, collinear, or NaN input
    # Horn's key matrix N (symmetric, traceless)
    n00 = sxx + syy + szz
    n01 = syz - szy
    n02 = szx - sxz
    n03 = sxy - syx
    n11 = sxx - syy - szz
    n12 = sxy + syx
    n13 = szx + sxz
    n22 = -sxx + syy - szz
    n23 = syz + szy
    n33 = -sxx - syy + szz
    # characteristic polynomial lambda^4 + c2 lambda^2 + c1 lambda + c0
    c2 = -2.0 * (
        sxx * sxx
        + sxy * sxy
        + sxz * sxz
        + syx * syx
        + syy * syy
        + syz * syz
        + szx * szx
        + szy * szy
        + szz * szz
    )
    det_s = sxx * (syy * szz - syz * szy) - sxy * (syx * szz - syz * szx) + sxz * (syx * szy - syy * szx)
    c1 = -8.0 * det_s
    d0 = n00 * n11 - n01 * n01
    d1 = n00 * n12 - n01 * n02
    d2 = n00 * n13 - n01 * n03
    d3 = n01 * n12 - n11 * n02
    d4 = n01 * n13 - n11 * n03
    d5 = n02 * n13 - n12 * n03
    e5 = n22 * n33 - n23 * n23
    e4 = n12 * n33 - n13 * n23
    e3 = n12 * n23 - n13 * n22
    e2 = n02 * n33 - n03 * n23
    e1 = n02 * n23 - n03 * n22
    e0 = n02 * n13 - n03 * n12
    c0 = d0 * e5 - d1 * e4 + d2 * e3 + d3 * e2 - d4 * e1 + d5 * e0
    lam = 0.5 * (ga + gb)  # an upper bound of the largest root: Newton descends monotonically
    for _ in range(60):
        l2 = lam * lam
        f = (l2 + c2) * l2 + c1 * lam + c0
        fp = (4.0 * l2 + 2.0 * c2) * lam + c1
        if fp == 0.0:
            break
        step = f / fp
        lam -= step
        if abs(step) <= 1e-13 * abs(lam) + 1e-300:
            break
    # eigenvector: a row of adj(N - lam I), which has rank one
    a00 = n00 - lam
    a11 = n11 - lam
    a22 = n22 - lam
    a33 = n33 - lam
    s0 = a00 * a11 - n01 * n01
    s1 = a00 * n12 - n01 * n02
    s2 = a00 * n13 - n01 * n03
    s3 = n01 * n12 - a11 * n02
    s4 = n01 * n13 - a11 * n03
    s5 = n02 * n13 - n12 * n03
    k5 = a22 * a33 - n23 * n23
    k4 = n12 * a33 - n13 * n23
    k3 = n12 * n23 - n13 * a22
    k2 = n02 * a33 - n03 * n23
    k1 = n02 * n23 - n03 * a22
    k0 = n02 * n13 - n03 * n12
    j00 = a11 * k5 - n12 * k4 + n13 * k3
    j11 = a00 * k5 - n02 * k2 + n03 * k1
    j22 = n03 * s4 - n13 * s2 + a33 * s0
    j33 = n02 * s3 - n12 * s1 + a22 * s0
    big = max(abs(j00), abs(j11), abs(j22), abs(j33))
    if big == abs(j00):
        qw, qx, qy, qz = (
            j00,
            -n01 * k5 + n02 * k4 - n03 * k3,
            n13 * s5 - n23 * s4 + a33 * s3,
            -n12 * s5 + a22 * s4 - n23 * s3,
        )
    elif big == abs(j11):
        qw, qx, qy, qz = (
            -n01 * k5 + n12 * k2 - n13 * k1,
            j11,
            -n03 * s5 + n23 * s2 - a33 * s1,
            n02 * s5 - a22 * s2 + n23 * s1,
        )
    elif big == abs(j22):
        qw, qx, qy, qz = (
            n01 * k4 - a11 * k2 + n13 * k0,
            -a00 * k4 + n01 * k2 - n03 * k0,
            j22,
            -n02 * s4 + n12 * s2 - n23 * s0,
        )
    else:
        qw, qx, qy, qz = (
            -n01 * k3 + a11 * k1 - n12 * k0,
            a00 * k3 - n01 * k1 + n02 * k0,
            -n03 * s3 + n13 * s1 - n23 * s0,
            j33,
        )
    qn = qw * qw + qx * qx + qy * qy + qz * qz
    if not qn > 0.0 or qn != qn:
        return None
    s = 2.0 / qn
    wx, wy, wz = s * qw * qx, s * qw * qy, s * qw * qz
    xx, xy, xz = s * qx * qx, s * qx * qy, s * qx * qz
    yy, yz, zz = s * qy * qy, s * qy * qz, s * qz * qz
    r00, r01, r02 = 1.0 - yy - zz, xy - wz, xz + wy
    r10, r11, r12 = xy + wz, 1.0 - xx - zz, yz - wx
    r20, r21, r22 = xz - wy, yz + wx, 1.0 - xx - yy
    t = (
        bx - (r00 * ax + r01 * ay + r02 * az),
        by - (r10 * ax + r11 * ay + r12 * az),
        bz - (r20 * ax + r21 * ay + r22 * az),
    )
    rms = math.sqrt(max(ga + gb - 2.0 * lam, 0.0) * inv)
    return (r00, r01, r02, r10, r11, r12, r20, r21, r22), t, rms


def is_degenerate(points: np.ndarray) -> bool:
    """True when (m, 3) ``points`` are fewer than 3, coincident or collinear (or not finite)."""
    p = np.asarray(points, dtype=np.float64)
    if p.shape[0] < 3 or not np.isfinite(p).all():
        return True
    c = p - p.mean(axis=0)
    s = c.T @ c
    tr = float(np.trace(s))
    i2 = 0.5 * (tr * tr - float(np.sum(s * s)))
    return not (tr > 1e-300 and i2 > DEGENERATE_TOL * tr * tr)


def kabsch_svd(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Reference rigid fit by SVD (Kabsch with the determinant fix against reflections).

    Args:
        src: (m, 3) moving points; dst: (m, 3) targets.
    Returns:
        ``(R (3, 3), t (3,), rms)`` with ``R @ src_i + t ~ dst_i``.
    Raises:
        StabiliseError: degenerate ``src``.
    """
    a = np.asarray(src, dtype=np.float64)
    b = np.asarray(dst, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] != 3:
        raise StabiliseError(f"point sets must both be (m, 3), got {a.shape} and {b.shape}")
    if is_degenerate(a):
        raise StabiliseError("head markers are fewer than 3, coincident or collinear: no unique rotation")
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    h = (a - ca).T @ (b - cb)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    t = cb - r @ ca
    res = a @ r.T + t - b
    return r, t, float(np.sqrt(np.sum(res * res) / a.shape[0]))


def fit_rigid_batch(
    src: np.ndarray, dst: np.ndarray, valid: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Kabsch by SVD for many frames at once, each with its own set of valid markers.

    Args:
        src: (n, m, 3) moving markers per frame (NaN allowed where not valid).
        dst: (m, 3) fixed targets.
        valid: (n, m) bool; default: finite markers.
    Returns:
        ``R (n, 3, 3)``, ``t (n, 3)``, ``rms (n,)``, ``ok (n,)`` bool. Frames that are not ok (fewer than 3
        valid markers or degenerate) get the identity, zero translation and NaN rms.
    """
    a = np.asarray(src, dtype=np.float64)
    b = np.asarray(dst, dtype=np.float64)
    vmask = np.asarray(np.isfinite(a).all(axis=2) if valid is None else valid, dtype=bool)
    w = vmask.astype(np.float64)
    cnt = w.sum(axis=1)
    a0 = np.where(vmask[:, :, None], a, 0.0)
    safe = np.maximum(cnt, 1.0)[:, None]
    ca = (a0 * w[:, :, None]).sum(axis=1) / safe
    cb = (w @ b) / safe
    ac = (a0 - ca[:, None, :]) * w[:, :, None]
    bc = (b[None, :, :] - cb[:, None, :]) * w[:, :, None]
    h = np.einsum("nmi,nmj->nij", ac, bc)
    scat = np.einsum("nmi,nmj->nij", ac, ac)
    tr = np.trace(scat, axis1=1, axis2=2)
    i2 = 0.5 * (tr * tr - np.sum(scat * scat, axis=(1, 2)))
    ok = (cnt >= 3) & (tr > 1e-300) & (i2 > DEGENERATE_TOL * tr * tr)
    h[~ok] = np.eye(3)
    u, _, vt = np.linalg.svd(h)
    v = np.swapaxes(vt, 1, 2)
    ut = np.swapaxes(u, 1, 2)
    d = np.sign(np.linalg.det(v @ ut))
    d[d == 0] = 1.0
    v[:, :, 2] *= d[:, None]
    r = v @ ut
    r[~ok] = np.eye(3)
    t = cb - np.einsum("nij,nj->ni", r, ca)
    t[~ok] = 0.0
    res = (np.einsum("nij,nmj->nmi", r, a0) + t[:, None, :] - b[None]) * w[:, :, None]
    rms = np.sqrt(np.sum(res * res, axis=(1, 2)) / safe[:, 0])
    rms[~ok] = np.nan
    return r, t, rms, ok


_AXIS = {"x": 0, "y": 1, "z": 2}


def axis_vector(spec: str) -> np.ndarray:
    """``"+z"`` / ``"-y"`` / ``"x"`` -> unit vector (3,)."""
    s = spec.strip().lower()
    sign = -1.0 if s.startswith("-") else 1.0
    name = s.lstrip("+-")
    if name not in _AXIS:
        raise StabiliseError(f"axis {spec!r} is not one of +x -x +y -y +z -z")
    v = np.zeros(3)
    v[_AXIS[name]] = sign
    return v


def axes_from_layout(up: str, forward: str) -> np.ndarray:
    """MPEG-4 axes from layout ``[axes]``: (3, 3) rows = face left, up, forward in recording coordinates.

    ``left = up x forward`` (right-handed, as MPEG-4 x = left, y = up, z = forward).
    """
    u, f = axis_vector(up), axis_vector(forward)
    if abs(float(u @ f)) > 0.5:
        raise StabiliseError(f"layout axes up={up} and forward={forward} are not perpendicular")
    return np.stack([np.cross(u, f), u, f])


def axes_from_neutral(
    neutral: np.ndarray, points: Mapping[str, int], head_centroid: np.ndarray
) -> np.ndarray:
    """MPEG-4 axes derived from the neutral face (recording coordinates): (3, 3) rows = left, up, forward.

    Rule: ``left`` = mouth corner 8.3 - 8.4 (else 2.4 - 2.5, else eye 3.5 - 3.6, cheek 5.1 - 5.2 or
    5.3 - 5.4); ``up`` = head-marker centroid - chin (2.1, else 2.10, else the mean of the face markers),
    made orthogonal to ``left``; ``forward = left x up``.

    Args:
        neutral: (n_face, 3) raw neutral face markers.
        points: feature point -> index into ``neutral``.
        head_centroid: (3,) centroid of the neutral head markers.
    """
    nb = np.asarray(neutral, dtype=np.float64)
    left = None
    for a, b in (("8.3", "8.4"), ("2.4", "2.5"), ("3.5", "3.6"), ("5.1", "5.2"), ("5.3", "5.4")):
        if a in points and b in points:
            left = nb[points[a]] - nb[points[b]]
            break
    if left is None:
        raise StabiliseError(
            "cannot derive the face's left: the layout needs a left/right pair (8.3+8.4, 2.4+2.5, 3.5+3.6, "
            "5.1+5.2 or 5.3+5.4) or an [axes] section"
        )
    low = None
    for fp in ("2.1", "2.10"):
        if fp in points:
            low = nb[points[fp]]
            break
    if low is None:
        low = nb.mean(axis=0)
    up = np.asarray(head_centroid, dtype=np.float64) - low
    nl = float(np.linalg.norm(left))
    if not nl > 0:
        raise StabiliseError("the neutral face's left and right points coincide: cannot derive axes")
    left = left / nl
    up = up - (up @ left) * left
    nu = float(np.linalg.norm(up))
    if not nu > 1e-9 * nl:
        raise StabiliseError("the neutral face's up direction is parallel to its left: cannot derive axes")
    up = up / nu
    return np.stack([left, up, np.cross(left, up)])


def stabilise_batch(
    head: np.ndarray, face: np.ndarray, head_neutral: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stabilise many frames at once (training): face markers in MPEG-4 axes relative to the neutral head.

    Args:
        head: (n, n_head, 3) raw head markers (NaN = missing); face: (n, n_face, 3) raw face markers.
        head_neutral: (n_head, 3) neutral head markers in MPEG-4 axes.
    Returns:
        ``(stabilised face (n, n_face, 3), head rms (n,), ok (n,))``; frames that are not ok are NaN.
    """
    r, t, rms, ok = fit_rigid_batch(head, head_neutral)
    out = np.einsum("nij,nmj->nmi", r, face) + t[:, None, :]
    out[~ok] = np.nan
    return out, rms, ok
