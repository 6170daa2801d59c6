"""Video re-synthesis: a clean background plate and re-textured features (thesis 7.5).

Plain functions first, then the nodes ``BackgroundPlate`` and ``Retexture``.
"""

from __future__ import annotations

import numpy as np

TRANSFORM_KINDS = ("similarity", "affine")


# ----------------------------------------------------------------------------- transforms


def fit_reference_transforms(reference, polygons, kind: str = "similarity"):
    """Least-squares transforms mapping a reference polygon onto tracked polygons.

    ``reference`` is ``(V, 2)`` (frame-1 coordinates, ``Skeleton.features[f].reference``),
    ``polygons`` is ``(T, V, 2)`` (``Tracks.polygons[f]``), NaN where a vertex is lost.
    ``kind`` is ``"similarity"`` (rotation, uniform scale, translation: the doll's own
    model, and less sensitive to tracker noise) or ``"affine"`` (also follows shear).

    Returns ``(A, b, ok)``: ``A`` ``(T, 2, 2)``, ``b`` ``(T, 2)`` with
    ``polygon[t] ~= reference @ A[t].T + b[t]``, and ``ok`` ``(T,)`` False where too
    few vertices are visible (2 for a similarity, 3 non-collinear for an affine); those
    frames get NaN transforms.  This is the "original pose" of a feature at a source
    frame that re-texturing maps texture through (issue 7), and works for any tracks.
    """
    ref = np.asarray(reference, dtype=np.float64)
    pol = np.asarray(polygons, dtype=np.float64)
    if pol.ndim == 2:
        pol = pol[None]
    if kind not in TRANSFORM_KINDS:
        raise ValueError(f"unknown transform kind {kind!r}")
    T = pol.shape[0]
    w = (np.isfinite(pol).all(axis=2) & np.isfinite(ref).all(axis=1)[None]).astype(np.float64)
    n = w.sum(axis=1)                                              # (T,)
    A = np.full((T, 2, 2), np.nan)
    b = np.full((T, 2), np.nan)
    ok = n >= (2 if kind == "similarity" else 3)
    if not ok.any():
        return A, b, ok
    refz = np.nan_to_num(ref)[None]                                # (1, V, 2)
    polz = np.where(w[..., None] > 0, pol, 0.0)
    nn = np.maximum(n, 1.0)[:, None]
    mu_r = (w[..., None] * refz).sum(1) / nn                       # (T, 2)
    mu_p = (w[..., None] * polz).sum(1) / nn
    rc = (refz - mu_r[:, None]) * w[..., None]
    pc = (polz - mu_p[:, None]) * w[..., None]
    if kind == "similarity":
        # x' = a x - c y, y' = c x + a y (closed form of the centred least squares)
        den = (rc ** 2).sum(axis=(1, 2))
        a = (rc * pc).sum(axis=(1, 2))
        c = (rc[..., 0] * pc[..., 1] - rc[..., 1] * pc[..., 0]).sum(1)
        good = ok & (den > 1e-12)
        a = a[good] / den[good]
        c = c[good] / den[good]
        A[good] = np.stack([np.stack([a, -c], -1), np.stack([c, a], -1)], -2)
        ok = good
    else:
        # centred normal equations: A = (P^T R)(R^T R)^-1, per frame
        RR = np.einsum("tvi,tvj->tij", rc, rc)
        PR = np.einsum("tvi,tvj->tij", pc, rc)
        det = np.linalg.det(RR)
        scale = np.einsum("tii->t", RR) ** 2
        good = ok & (np.abs(det) > 1e-9 * np.maximum(scale, 1e-300))
        A[good] = PR[good] @ np.linalg.inv(RR[good])
        ok = good
    b[ok] = mu_p[ok] - np.einsum("tij,tj->ti", A[ok], mu_r[ok])
    return A, b, ok


def apply_transform(A, b, points):
    """``points @ A.T + b`` for one transform (``A`` ``(2, 2)``, ``b`` ``(2,)``)."""
    return np.asarray(points, dtype=np.float64) @ np.asarray(A).T + np.asarray(b)
