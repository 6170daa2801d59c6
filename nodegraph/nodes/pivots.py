"""Inter-feature pivot points (thesis 7.2) and their quality terms (7.3, eq. 7.22-7.24).

For an ordered pair of tracked features (A, B) we estimate the *static pivot of A about
B*: the point, fixed in B's frame, about which A rotates.  It is returned in **B's
frame-1 coordinates**: world pixels at B's reference frame, which is the first frame of
the Tracks, or B's first usable frame when B is not visible there (docs/thesis.md item 13;
the pivot lives in B's frame, so only B's visibility decides, and a Skeleton built from
it agrees with B's frame-1 reference polygon).

Everything starts from A's motion in B's frame, eq. 7.1::

    A'_t = B_1 (B_t)^+ A_t        (homogeneous coordinates, general affine)

i.e. every frame of A is mapped by the affine that best takes B_t onto B_1
(:func:`feature_frame_transforms` with ``mapping="affine"``, docs/thesis.md item 2).  The
methods then find the fixed point of the motion of A':

``affine_svd``
    algorithm 1, eq. 7.2-7.11: per interval [t, t+Δ] the similarity A'_t -> A'_{t+Δ}
    is the null vector of a 2n x 5 system (SVD, stacked over intervals), its fixed
    point p = (I - R)^-1 m (docs/thesis.md item 3).
``motion_field``
    algorithm 2, eq. 7.12-7.21: the fixed point of the general affine M between the
    two samples, in barycentric coordinates of the largest-area vertex triangle
    (docs/thesis.md item 4); θ for its weight comes from algorithm 1.
``circle_hough``
    algorithm 3: circles through each vertex's three samples (t, t+⌊Δ/2⌋, t+Δ) vote
    in a bounded (x, y, r) accumulator; the peak is refined by weighted mean-shift over
    the votes (docs/thesis.md items 5, 7).
``bisector_hough``
    algorithm 4: both perpendicular bisectors of each vertex's chords are rasterised
    into a bounded 2-D accumulator; the peak is refined by a (Gaussian-weighted)
    least-squares intersection of the bisectors near it (docs/thesis.md items 6, 7).
``joint_least_squares`` (ours, the default)
    one static pivot fitted jointly to *all* frames: B's frames are mapped by a
    similarity onto B's Procrustes-mean shape placed at B's frame-1 pose (a denoised
    reference instead of B's single noisy frame-1 sample, and 4 instead of 6
    parameters per frame), then A' is fitted by the rigid model
    ``A'_t,i = p + R(θ_t) w_i`` (pivot p, A's shape w about the pivot, one angle per
    frame) by alternating closed-form steps: the maximum-likelihood fit of a rigid
    rotation about a static pivot for A'.  Last, B's frame-1 pose is re-located from
    both features' frame-1 vertices (:func:`refine_frame1_pose`): B's own vertices
    alone put a floor of about sigma/sqrt(n_B) under any estimate, and A's carry the
    same information through the joint.  Needs no interval or weighting; on the
    Figure 7-2 benchmark it is within a few percent of the Cramér-Rao bound.
``maximum_likelihood`` (ours, slower)
    starts from ``joint_least_squares`` and fits the full model of both features at
    once (:func:`fit_rigid_pair`: B's shape and similarity pose per frame, A's shape
    and angle per frame, the pivot) by Levenberg-Marquardt with a Schur complement
    over the per-frame parameters.  A's vertices then also inform B's pose through
    the pivot in every frame, not only frame 1; on the Figure 7-2 benchmark
    it reaches the Cramér-Rao bound (~0.5 sigma), about as ``joint_least_squares``
    does, at ~5-50x its cost; kept as the reference fit.

Per-interval results ("estimates", "weights", "angles") are kept for every method that
has intervals; the interval methods combine them by the weighted mean Σωp/Σω (eq. 7.10
as corrected in docs/thesis.md item 7), with ω from :func:`rotation_weights` (eq. 7.11 /
docs/thesis.md item 1).

Degenerate input (see :func:`estimate_pivot`): a feature with fewer than 3 vertices, or
collinear in every frame it is seen, raises :class:`~nodegraph.errors.InputDataError`
naming the feature, since no affine frame can be fitted to it (docs/thesis.md item 2).
Everything else gives a result flagged ``reliable=False`` with a ``note`` saying why:
no rotation (pure translation or scale), too few co-visible frames for one interval, a
feature never visible.  Frames where either feature is missing (any NaN vertex) or
collinear are skipped; intervals with θ ≈ 0 get weight 0 and are dropped, never divided
by.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field, replace

import numpy as np

from ..errors import InputDataError, NodegraphError
from ..graph.node import Input, Node, Output, Param
from ..graph.types import PivotPair, Pivots, Tracks
from .plots import plot_path

#: every method :func:`estimate_pivot` accepts (the first is EstimatePivots' default)
METHODS = ("joint_least_squares", "affine_svd", "motion_field", "circle_hough",
           "bisector_hough", "maximum_likelihood")
#: interval confidence weights (eq. 7.11, docs/thesis.md item 1)
WEIGHTINGS = ("half_angle", "literal", "inverse_variance", "uniform")
#: how B's motion is removed from A's (eq. 7.1)
MAPPINGS = ("affine", "similarity")
#: the mapping each method uses (the thesis's methods use eq. 7.1 as printed)
METHOD_MAPPING = {"affine_svd": "affine", "motion_field": "affine",
                  "circle_hough": "affine", "bisector_hough": "affine",
                  "joint_least_squares": "similarity",
                  "maximum_likelihood": "similarity"}
DEFAULT_METHOD = "joint_least_squares"

#: an interval whose rotation |θ| is below this (radians) has no usable fixed point
ANGLE_EPS = 1e-7
#: relative singular-value ratio below which a polygon counts as collinear
COLLINEAR_TOL = 1e-8


# ----------------------------------------------------------------------------- helpers


def _as_complex(xy: np.ndarray) -> np.ndarray:
    """(..., 2) real points -> (...) complex x + iy (2-D geometry is complex algebra)."""
    return xy[..., 0] + 1j * xy[..., 1]


def _as_real(z: np.ndarray) -> np.ndarray:
    return np.stack([z.real, z.imag], axis=-1)


def _apply_affine(points: np.ndarray, matrices: np.ndarray) -> np.ndarray:
    """Apply (F, 2, 3) affines x' = L x + t to (F, n, 2) points."""
    return np.einsum("fij,fnj->fni", matrices[:, :, :2], points) + matrices[:, None, :, 2]


def _invert_affine(matrices: np.ndarray) -> np.ndarray:
    """Inverse of (F, 2, 3) affines (NaN stays NaN)."""
    out = np.full_like(matrices, np.nan)
    ok = np.isfinite(matrices).all(axis=(1, 2))
    if ok.any():
        L = matrices[ok, :, :2]
        det = L[:, 0, 0] * L[:, 1, 1] - L[:, 0, 1] * L[:, 1, 0]
        inv = np.stack([np.stack([L[:, 1, 1], -L[:, 0, 1]], -1),
                        np.stack([-L[:, 1, 0], L[:, 0, 0]], -1)], -2) / det[:, None, None]
        out[ok, :, :2] = inv
        out[ok, :, 2] = -np.einsum("fij,fj->fi", inv, matrices[ok, :, 2])
    return out


def check_feature(polygons: np.ndarray, name: str = "feature") -> np.ndarray:
    """Frames in which a feature is usable: every vertex finite and not collinear.

    ``polygons`` is ``(frames, vertices, 2)``.  Returns a ``(frames,)`` bool mask.
    Raises :class:`InputDataError` naming the feature when it has fewer than 3 vertices
    or its vertices are collinear in every frame where it is seen: eq. 7.1 fits a
    general affine to the feature, which needs 3 non-collinear vertices (docs/thesis.md
    item 2).  A feature never visible gives an all-False mask (not an error: the pairs
    it is in are reported unreliable).
    """
    polygons = np.asarray(polygons, dtype=np.float64)
    if polygons.ndim != 3 or polygons.shape[2] != 2:
        raise InputDataError(f"feature {name!r}: polygons must be (frames, vertices, 2), "
                             f"got shape {polygons.shape}")
    if polygons.shape[1] < 3:
        raise InputDataError(f"feature {name!r} has {polygons.shape[1]} vertices; pivot "
                             "estimation needs at least 3 non-collinear vertices "
                             "(eq. 7.1)")
    finite = np.isfinite(polygons).all(axis=(1, 2))
    usable = finite.copy()
    if finite.any():
        centred = polygons[finite] - polygons[finite].mean(axis=1, keepdims=True)
        sv = np.linalg.svd(centred, compute_uv=False)           # (frames, 2)
        usable[finite] = sv[:, 1] > COLLINEAR_TOL * np.maximum(sv[:, 0], 1e-300)
        if not usable.any():
            raise InputDataError(f"feature {name!r}: its vertices are collinear in every "
                                 "frame where it is visible; pivot estimation needs 3 "
                                 "non-collinear vertices (eq. 7.1)")
    return usable


# ----------------------------------------------------------------------------- eq. 7.1


@dataclass(frozen=True, eq=False)
class FrameTransforms:
    """The transforms that take a feature's frames back to its frame-1 pose (eq. 7.1).

    ``matrices[t]`` is the ``(2, 3)`` affine ``x -> L x + t`` from world coordinates at
    frame ``t`` to B's frame-1 coordinates (NaN where B is unusable); ``valid`` marks
    the usable frames; ``reference_index`` is B's frame 1 (the first usable frame);
    ``reference`` the polygon the frames were fitted to (B's frame-1 vertices for
    ``"affine"``, the Procrustes mean placed at B's frame-1 pose for ``"similarity"``).
    """

    matrices: np.ndarray
    valid: np.ndarray
    reference_index: int
    reference: np.ndarray
    mapping: str

    def inverse(self) -> np.ndarray:
        """(F, 2, 3) affines from B's frame-1 coordinates to world at each frame."""
        return _invert_affine(self.matrices)


def procrustes_mean(polygons: np.ndarray, reference_index: int = 0, iterations: int = 50,
                    tol: float = 1e-12) -> tuple[np.ndarray, np.ndarray]:
    """Generalised Procrustes (similarity) mean of ``(frames, n, 2)`` complete polygons.

    Returns ``(mean, alphas)``: the mean shape as an ``(n, 2)`` polygon placed at the
    best similarity fit to frame ``reference_index`` (so it is that frame's polygon with
    the noise of the other frames averaged away, docs/thesis.md item 13), and per frame the
    complex similarity factor ``alpha`` (scale * e^{iθ}) that maps the frame's centred
    vertices onto the mean's centred vertices.
    """
    z = _as_complex(polygons)
    centroids = z.mean(axis=1, keepdims=True)
    zc = z - centroids
    energy = np.sum(np.abs(zc) ** 2, axis=1)
    target = zc[reference_index]
    mean = target.copy()
    for _ in range(iterations):
        alphas = np.sum(np.conj(zc) * mean, axis=1) / energy
        new = (alphas[:, None] * zc).mean(axis=0)
        # fix the gauge (scale and rotation) to the reference frame's sample
        new = new * (np.vdot(new, target) / np.vdot(new, new))
        done = np.max(np.abs(new - mean)) <= tol * (np.sqrt(energy.mean()) + 1e-300)
        mean = new
        if done:
            break
    alphas = np.sum(np.conj(zc) * mean, axis=1) / energy
    return _as_real(mean + centroids[reference_index, 0]), alphas


def feature_frame_transforms(b: np.ndarray, mapping: str = "affine", name: str = "B",
                             usable: np.ndarray | None = None) -> FrameTransforms:
    """Per-frame transforms that subtract B's motion: world at t -> B's frame 1.

    ``mapping="affine"`` is eq. 7.1 as printed, ``B_1 (B_t)^+`` with homogeneous
    coordinates: the least-squares general affine taking B_t's vertices onto B_1's
    (computed in centred form, which is the same solution, better conditioned).
    ``mapping="similarity"`` takes B_t onto B's Procrustes mean placed at B's frame-1
    pose by a least-squares similarity: 4 parameters per frame instead of 6, and a
    reference that carries the noise of all frames averaged instead of frame 1's.
    Raises :class:`InputDataError` as :func:`check_feature` does.
    """
    if mapping not in MAPPINGS:
        raise ValueError(f"mapping must be one of {MAPPINGS}, got {mapping!r}")
    b = np.asarray(b, dtype=np.float64)
    valid = check_feature(b, name) if usable is None else np.asarray(usable, bool)
    n_frames = b.shape[0]
    matrices = np.full((n_frames, 2, 3), np.nan)
    if not valid.any():
        return FrameTransforms(matrices, valid, 0, np.full(b.shape[1:], np.nan), mapping)
    ref_index = int(np.flatnonzero(valid)[0])
    frames = b[valid]
    if mapping == "affine":
        reference = b[ref_index]
        c_ref = reference.mean(axis=0)
        c_t = frames.mean(axis=1)
        X = frames - c_t[:, None, :]                       # (V, n, 2)
        Lt = np.linalg.pinv(X) @ (reference - c_ref)       # (V, 2, 2) = L^T
        L = np.swapaxes(Lt, 1, 2)
        t = c_ref - np.einsum("fij,fj->fi", L, c_t)
    else:
        reference, alphas = procrustes_mean(frames, reference_index=0)
        c_ref = reference.mean(axis=0)
        c_t = frames.mean(axis=1)
        L = np.stack([np.stack([alphas.real, -alphas.imag], -1),
                      np.stack([alphas.imag, alphas.real], -1)], -2)
        t = c_ref - np.einsum("fij,fj->fi", L, c_t)
    matrices[valid, :, :2] = L
    matrices[valid, :, 2] = t
    return FrameTransforms(matrices, valid, ref_index, reference, mapping)


def relative_motion(a: np.ndarray, transforms: FrameTransforms,
                    usable_a: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A'_t: feature A mapped into B's frame-1 coordinates (eq. 7.1).

    Returns ``(a_prime, valid)``: ``(F, n, 2)`` (NaN where unusable) and the frames
    where both features are usable.
    """
    a = np.asarray(a, dtype=np.float64)
    ok_a = np.isfinite(a).all(axis=(1, 2)) if usable_a is None else usable_a
    valid = ok_a & transforms.valid
    a_prime = np.full_like(a, np.nan)
    if valid.any():
        a_prime[valid] = _apply_affine(a[valid], transforms.matrices[valid])
    return a_prime, valid


def frame1_polygon(a_prime: np.ndarray, valid: np.ndarray, ref: int) -> np.ndarray | None:
    """A' at B's frame 1 ``ref``, or at the first frame both are usable if A is not
    then; None if there is none."""
    if valid[ref]:
        return a_prime[ref]
    return a_prime[np.flatnonzero(valid)[0]] if valid.any() else None


# ----------------------------------------------------------------------------- weights


def rotation_weights(theta: np.ndarray, weighting: str = "half_angle") -> np.ndarray:
    """Confidence weight ω(θ) of an interval's pivot estimate (eq. 7.11).

    ``half_angle`` |sin(θ/2)| (default: zero for no rotation, one at θ = π, as the text
    says; docs/thesis.md item 1), ``literal`` |sin 2θ| (as printed), ``inverse_variance``
    1 - cos θ (the estimate's variance goes as 1/|I - R|^2 = 1/(2 - 2cos θ)),
    ``uniform`` 1.  Intervals with |θ| < ANGLE_EPS get 0 whatever the weighting.
    """
    theta = np.asarray(theta, dtype=np.float64)
    if weighting == "half_angle":
        w = np.abs(np.sin(theta / 2))
    elif weighting == "literal":
        w = np.abs(np.sin(2 * theta))
    elif weighting == "inverse_variance":
        w = 1 - np.cos(theta)
    elif weighting == "uniform":
        w = np.ones_like(theta)
    else:
        raise ValueError(f"weighting must be one of {WEIGHTINGS}, got {weighting!r}")
    return np.where(np.isfinite(theta) & (np.abs(theta) >= ANGLE_EPS), w, 0.0)


def weighted_mean_pivot(estimates: np.ndarray, weights: np.ndarray) -> np.ndarray | None:
    """Σ ω p / Σ ω over intervals (eq. 7.10 as corrected in docs/thesis.md item 7).

    The printed (1/N) Σ ω p shrinks the pivot towards the origin.  None if Σ ω = 0.
    """
    w = np.where(np.isfinite(estimates).all(axis=1), weights, 0.0)
    total = w.sum()
    if not total > 0:
        return None
    return (w[:, None] * np.nan_to_num(estimates)).sum(axis=0) / total


# ----------------------------------------------------------------------------- intervals


def interval_samples(valid: np.ndarray, interval: int, stride: int = 1,
                     samples: int = 2) -> np.ndarray:
    """Frame indices of the intervals [t, t+Δ] (and t+⌊Δ/2⌋ for three-sample methods).

    One interval per start t = 0, stride, 2*stride, ... whose samples are all usable
    (docs/thesis.md item 7: every start gives frames - Δ intervals).  Returns
    ``(K, samples)`` int indices, columns in time order.
    """
    valid = np.asarray(valid, bool)
    interval = int(interval)
    if interval < 1:
        raise ValueError("interval must be at least 1 frame")
    starts = np.arange(0, len(valid) - interval, max(int(stride), 1))
    if samples == 2:
        idx = np.stack([starts, starts + interval], axis=1)
    else:
        idx = np.stack([starts, starts + interval // 2, starts + interval], axis=1)
    if idx.size == 0:
        return idx.reshape(0, samples)
    return idx[valid[idx].all(axis=1)]


# ------------------------------------------------------------------- algorithm 1 (7.2-7.9)


def affine_svd_intervals(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Algorithm 1 on stacked intervals: pivot and angle of the similarity x -> y.

    ``x``, ``y`` are ``(K, n, 2)`` samples of A' at t and t+Δ.  For each interval the
    2n x 5 system of eq. 7.5 is solved by SVD (all intervals in one stacked call); its
    null vector, scaled so the last entry is 1, gives (cos θ, sin θ, m1, m2), θ by
    atan2, and the pivot from eq. 7.7, p = (I - R)^-1 m (a 2x2 solve, docs/thesis.md item
    3; R keeps the fitted entries, so p is the exact fixed point of the fitted map).
    Returns ``(pivots (K, 2), theta (K,))``; pivots are NaN where θ ≈ 0 (undefined).
    """
    K, n = x.shape[:2]
    D = np.zeros((K, 2 * n, 5))
    D[:, 0::2, 0] = x[..., 0]
    D[:, 0::2, 1] = -x[..., 1]
    D[:, 0::2, 2] = 1
    D[:, 0::2, 4] = -y[..., 0]
    D[:, 1::2, 0] = x[..., 1]
    D[:, 1::2, 1] = x[..., 0]
    D[:, 1::2, 3] = 1
    D[:, 1::2, 4] = -y[..., 1]
    # thin SVD: only V is used (the full U is (K, 2n, 2n), seconds and GBs for dense
    # polygons); 2n >= 6 > 5, so V is whole
    v = np.linalg.svd(D, full_matrices=False)[2][:, -1, :]   # (K, 5) null vectors
    scale = v[:, 4]
    ok = np.abs(scale) > 1e-12 * np.linalg.norm(v, axis=1)
    v = v / np.where(ok, scale, 1.0)[:, None]
    c, s, m = v[:, 0], v[:, 1], v[:, 2:4]
    theta = np.where(ok, np.arctan2(s, c), np.nan)
    det = (1 - c) ** 2 + s ** 2
    ok &= (np.abs(theta) >= ANGLE_EPS) & (det > 0)
    safe = np.where(ok, det, 1.0)
    # (I - R)^-1 = [[1-c, -s], [s, 1-c]] / det  with  I - R = [[1-c, s], [-s, 1-c]]
    px = ((1 - c) * m[:, 0] - s * m[:, 1]) / safe
    py = (s * m[:, 0] + (1 - c) * m[:, 1]) / safe
    pivots = np.where(ok[:, None], np.stack([px, py], axis=1), np.nan)
    return pivots, theta


# ----------------------------------------------------------------- algorithm 2 (7.12-7.21)


def motion_field_intervals(x: np.ndarray, y: np.ndarray, valid: np.ndarray | None = None
                           ) -> np.ndarray:
    """Algorithm 2 on stacked intervals: the fixed point of the affine x -> y.

    M = A'_{t+Δ} (A'_t)^+ (eq. 7.12, least squares; computed in centred form, the same
    solution).  With X the three vertices of largest triangle area (docs/thesis.md item 4)
    the pivot p = X α solves V α = 0, V = (M - I) X (eq. 7.21), with the barycentric
    constraint Σα = 1 added as a third row: a 3x3 solve per interval, batched.
    ``valid`` marks intervals to solve (others, e.g. θ ≈ 0, give NaN).
    Returns ``(K, 2)`` pivots.
    """
    K = x.shape[0]
    valid = np.ones(K, bool) if valid is None else np.asarray(valid, bool).copy()
    cx, cy = x.mean(axis=1), y.mean(axis=1)
    Lt = np.linalg.pinv(x - cx[:, None]) @ (y - cy[:, None])  # (K, 2, 2) = L^T
    L = np.swapaxes(Lt, 1, 2)
    tr = cy - np.einsum("kij,kj->ki", L, cx)
    # the triangle of largest area in each interval's first sample; C = n choose 3
    # triangles per interval, so intervals go in chunks of about 500k triangles (all at
    # once was (K, C, 3, 2): 600 MB for one pair of 80-vertex polygons)
    combos = np.array(list(itertools.combinations(range(x.shape[1]), 3)))
    best = np.empty(K, np.int64)
    step = max(1, 500_000 // max(len(combos), 1))
    for k0 in range(0, K, step):
        tri = x[k0:k0 + step][:, combos]                      # (chunk, C, 3, 2)
        e1, e2 = tri[:, :, 1] - tri[:, :, 0], tri[:, :, 2] - tri[:, :, 0]
        area = np.abs(e1[..., 0] * e2[..., 1] - e1[..., 1] * e2[..., 0])
        best[k0:k0 + step] = np.argmax(area, axis=1)
    X = x[np.arange(K)[:, None], combos[best]]                # (K, 3, 2) rows = vertices
    moved = np.einsum("kij,kvj->kvi", L, X) + tr[:, None, :]  # M X
    V = np.swapaxes(moved - X, 1, 2)                          # (K, 2, 3) = (M - I) X
    system = np.concatenate([V, np.ones((K, 1, 3))], axis=1)  # + barycentric row
    rhs = np.array([0.0, 0.0, 1.0])
    det = np.linalg.det(system)
    scale = np.abs(V).max(axis=(1, 2)) ** 2 + 1e-300
    valid &= np.abs(det) > 1e-12 * scale
    system[~valid] = np.eye(3)
    alpha = np.linalg.solve(system, np.broadcast_to(rhs, (K, 3))[..., None])[..., 0]
    pivots = np.einsum("kv,kvi->ki", alpha, X)
    pivots[~valid] = np.nan
    return pivots


# ------------------------------------------------------------------ algorithms 3 and 4


def chord_bisectors(p0: np.ndarray, p1: np.ndarray, p2: np.ndarray):
    """Perpendicular bisectors of each vertex's chords H2 = p1 - p0, H1 = p2 - p1.

    Inputs ``(K, n, 2)``.  Returns ``(normals (K, n, 2, 2), offsets (K, n, 2),
    theta (K, n))``: bisector j of a vertex is the line {p : normal_j . p = offset_j}
    (unit normal along the chord); θ is the angle between the two bisectors as
    lines, in [0, π/2] (docs/thesis.md item 5), what algorithms 3/4 weight by (eq. 7.11).
    Degenerate chords (a vertex that does not move) give NaN.
    """
    h2, h1 = p1 - p0, p2 - p1
    chords = np.stack([h2, h1], axis=2)                       # (K, n, 2, 2)
    mids = np.stack([(p0 + p1) / 2, (p1 + p2) / 2], axis=2)
    length = np.linalg.norm(chords, axis=-1)
    scale = np.maximum(np.linalg.norm(p1, axis=-1), 1.0)[..., None]
    ok = length > 1e-12 * scale
    normals = np.where(ok[..., None], chords / np.where(ok, length, 1.0)[..., None], np.nan)
    offsets = np.sum(normals * mids, axis=-1)
    cross = h2[..., 0] * h1[..., 1] - h2[..., 1] * h1[..., 0]
    dot = np.sum(h2 * h1, axis=-1)
    # the angle between the bisectors as *lines*, in [0, pi/2]: when the vertex turns
    # back inside the interval the chords are antiparallel (chord angle near pi) and
    # the bisectors nearly parallel, the worst-conditioned circle, not the best
    theta = np.where(ok.all(axis=-1), np.arctan2(np.abs(cross), np.abs(dot)), np.nan)
    return normals, offsets, theta


def circle_centres(normals: np.ndarray, offsets: np.ndarray):
    """Intersection of each vertex's two bisectors: its circle's centre (algorithm 3).

    Returns ``(K, n, 2)`` centres, NaN where the bisectors are (nearly) parallel.
    """
    n1, n2 = normals[..., 0, :], normals[..., 1, :]
    det = n1[..., 0] * n2[..., 1] - n1[..., 1] * n2[..., 0]
    ok = np.abs(det) > math.sin(ANGLE_EPS)
    safe = np.where(ok, det, 1.0)
    cx = (offsets[..., 0] * n2[..., 1] - offsets[..., 1] * n1[..., 1]) / safe
    cy = (n1[..., 0] * offsets[..., 1] - n2[..., 0] * offsets[..., 0]) / safe
    return np.where(ok[..., None], np.stack([cx, cy], axis=-1), np.nan)


def accumulator_bounds(*polygons: np.ndarray, margin: float = 0.5):
    """A square box around the features, grown by ``margin`` x its size (docs/thesis.md item 5).

    A dense accumulator over the whole frame is too large; the pivot of two features
    that touch lies near them.  Returns ``(lo (2,), size)``.
    """
    pts = np.concatenate([np.asarray(p).reshape(-1, 2) for p in polygons])
    pts = pts[np.isfinite(pts).all(axis=1)]
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    size = max(float((hi - lo).max()), 1.0) * (1 + 2 * margin)
    centre = (lo + hi) / 2
    return centre - size / 2, size


def circle_hough_pivot(centres: np.ndarray, radii: np.ndarray, weights: np.ndarray,
                       lo: np.ndarray, size: float, bins: int = 64,
                       vote_sigma_bins: float = 1.0, bandwidth_bins: float = 2.0,
                       iterations: int = 100):
    """Algorithm 3's accumulator: weighted Gaussian votes in (x, y, r), peak, mean-shift.

    ``centres`` ``(N, 2)``, ``radii`` ``(N,)``, ``weights`` ``(N,)`` (ω(θ) of each
    vote).  The votes are binned (numpy histogramdd with weights) and smoothed by a
    Gaussian filter, which is exactly "a Gaussian per vote" on the grid (docs/thesis.md
    item 5); the peak is then refined by weighted mean-shift with a Gaussian kernel
    over the votes themselves (docs/thesis.md item 7), so clean votes give the exact
    centre.  Returns the ``(x, y)`` of the mode, or None if no vote lands in the box.
    """
    from scipy.ndimage import gaussian_filter

    bin_size = size / bins
    r_bins = bins * 3 // 2                                    # r up to 1.5 x box size
    votes = np.column_stack([centres, radii])
    inside = (np.isfinite(votes).all(axis=1) & (weights > 0)
              & (votes[:, 0] >= lo[0]) & (votes[:, 0] < lo[0] + size)
              & (votes[:, 1] >= lo[1]) & (votes[:, 1] < lo[1] + size)
              & (votes[:, 2] < r_bins * bin_size))
    if not inside.any():
        return None
    votes, w = votes[inside], weights[inside]
    hist, edges = np.histogramdd(
        votes, bins=(bins, bins, r_bins), weights=w,
        range=((lo[0], lo[0] + size), (lo[1], lo[1] + size), (0, r_bins * bin_size)))
    hist = gaussian_filter(hist, vote_sigma_bins, mode="constant")
    peak = np.unravel_index(np.argmax(hist), hist.shape)
    mode = np.array([(edges[d][peak[d]] + edges[d][peak[d] + 1]) / 2 for d in range(3)])
    h2 = (bandwidth_bins * bin_size) ** 2
    for _ in range(iterations):
        k = w * np.exp(-np.sum((votes - mode) ** 2, axis=1) / (2 * h2))
        if not k.sum() > 0:
            break
        new = (k[:, None] * votes).sum(axis=0) / k.sum()
        shift = np.linalg.norm(new - mode)
        mode = new
        if shift < 1e-12 * size:
            break
    return mode[:2]


def lines_intersection(normals, offsets, weights):
    """Weighted least-squares point nearest to lines n . p = c, batched.

    ``normals`` ``(..., L, 2)``, ``offsets`` and ``weights`` ``(..., L)``.  Returns
    ``(..., 2)``, NaN where ill-posed (the lines nearly parallel, or too few).
    """
    A = np.einsum("...l,...li,...lj->...ij", weights, normals, normals)
    rhs = np.einsum("...l,...li,...l->...i", weights, normals, offsets)
    ev = np.linalg.eigvalsh(A)
    solvable = ev[..., 0] > 1e-9 * np.maximum(ev[..., 1], 1e-300)
    A[~solvable] = np.eye(2)
    p = np.linalg.solve(A, rhs[..., None])[..., 0]
    p[~solvable] = np.nan
    return p


def bisector_hough_pivot(normals: np.ndarray, offsets: np.ndarray, weights: np.ndarray,
                         lo: np.ndarray, size: float, bins: int = 128,
                         sigma_bins: float = 1.0, bandwidth_bins: float = 2.0,
                         iterations: int = 100):
    """Algorithm 4's accumulator: rasterised bisectors in 2-D, smoothed peak, refined.

    ``normals`` ``(L, 2)`` unit normals and ``offsets`` ``(L,)`` of the lines
    n . p = c, ``weights`` ``(L,)``.  Each line is sampled densely (half a bin apart)
    across the box and its samples binned with weight ω x step (weight per unit
    length), then the grid is smoothed by a Gaussian and the peak taken (docs/thesis.md
    item 6).  The peak is refined by the least-squares intersection of the bisectors,
    each weighted by ω x a Gaussian of its distance to the current estimate, iterated
    (docs/thesis.md item 7), so clean data gives the exact pivot.  Returns ``(2,)`` or
    None if nothing reaches the box.
    """
    from scipy.ndimage import gaussian_filter

    ok = np.isfinite(normals).all(axis=1) & np.isfinite(offsets) & (weights > 0)
    if ok.sum() < 2:
        return None
    normals, offsets, weights = normals[ok], offsets[ok], weights[ok]
    bin_size = size / bins
    centre = lo + size / 2
    half = size / math.sqrt(2)
    step = bin_size / 2
    s = np.arange(-half, half + step, step)
    foot = centre + normals * (offsets - normals @ centre)[:, None]   # nearest to centre
    direction = np.column_stack([-normals[:, 1], normals[:, 0]])
    hist = np.zeros(bins * bins)
    # lines in chunks of about 1M samples: all at once, the (L, S, 2) samples of a
    # 3000-frame pair took 1.7 GB
    chunk = max(1, 1_000_000 // len(s))
    for l0 in range(0, len(normals), chunk):
        sl = slice(l0, l0 + chunk)
        pts = foot[sl, None, :] + s[None, :, None] * direction[sl, None, :]  # (l, S, 2)
        w = np.broadcast_to((weights[sl] * step)[:, None], pts.shape[:2])
        # bin by integer index and bincount (as histogram2d does, several times faster)
        cell = np.floor((pts - lo) / bin_size).astype(np.int64)
        inside = ((cell >= 0) & (cell < bins)).all(axis=-1)
        hist += np.bincount(cell[inside][:, 0] * bins + cell[inside][:, 1],
                            weights=w[inside], minlength=bins * bins)
    hist = hist.reshape(bins, bins)
    if not hist.any():
        return None
    hist = gaussian_filter(hist, sigma_bins, mode="constant")
    i, j = np.unravel_index(np.argmax(hist), hist.shape)
    p = lo + (np.array([i, j]) + 0.5) * bin_size
    h2 = (bandwidth_bins * bin_size) ** 2
    for _ in range(iterations):
        dist = normals @ p - offsets
        k = weights * np.exp(-dist ** 2 / (2 * h2))
        new = lines_intersection(normals, offsets, k)
        if not np.isfinite(new).all():
            break
        shift = np.linalg.norm(new - p)
        p = new
        if shift < 1e-12 * size:
            break
    return p


# ------------------------------------------------------------- joint least squares (ours)


#: the models of A's motion about the pivot: a rigid turn, or a turn and a scale
#: (a part that turns out of the image plane foreshortens about its joint); "auto"
#: picks per pair by the Bayesian information criterion
MOTIONS = ("auto", "rigid", "similarity")


def _fit_about_pivot(z: np.ndarray, weights: np.ndarray | None, scaled: bool,
                     iterations: int = 500, tol: float = 1e-10,
                     start: np.ndarray | None = None):
    """Fit ``A'_t,i = p + R(θ_t) w_i`` to all frames at once: the rigid-rotation model,
    (``z`` ``(V, n)`` complex: frames x vertices, complete frames only).  Unknowns:
    the static pivot p, A's shape w about it and one rotation per frame; the fit
    minimises the summed squared vertex residuals (the maximum-likelihood fit under
    isotropic Gaussian vertex noise), each frame's weighted by ``weights`` (``(V,)``,
    default 1; the robust fit, :func:`robust_rotation_fit`, passes its IRLS weights),
    by alternating two exact steps, in complex arithmetic:

    * given the rotations u_t = e^{iθ_t}, p and w are linear; eliminating w gives
      ``p = (mean_t c_t - ū mean_t(conj(u_t) c_t)) / (1 - |ū|^2)``, c_t the centroid
      of A'_t, ū the mean of u_t and the means weighted (the centroid's circle fit
      with known angles);
    * given p and w, each u_t is the phase of Σ_i conj(w_i) (A'_t,i - p) (2-D
      Procrustes about the fixed pivot).

    ``scaled``: the similarity model ``A'_t,i = p + α_t w_i`` with a complex α_t (a
    turn and a scale per frame: a part that foreshortens as it turns out of the image
    plane keeps its joint fixed): the same steps with ``p = (Σ|α|² C - Σα D) /
    (Σ|α|² - |Σα|²)`` (C = Σ c_t, D = Σ conj(α_t) c_t, weighted means) and α_t the
    least-squares factor.  The rotations start from a Procrustes alignment of the
    frames, or from ``start`` (initial α: a warm start, e.g. the previous IRLS
    round's).  Returns ``(p or None, alpha (V,), w (n,))``."""
    wt = np.ones(len(z)) if weights is None else np.asarray(weights, float)
    wt = wt / max(wt.sum(), 1e-300)
    cent = z.mean(axis=1)
    scale = np.sqrt(np.mean(np.abs(z - cent[:, None]) ** 2)) + 1e-300

    def frame_factor(shape, pts):
        al = pts @ np.conj(shape)
        if scaled:
            return al / max(float(np.vdot(shape, shape).real), 1e-300)
        return al / np.maximum(np.abs(al), 1e-300)

    if start is None:
        # initial rotations (and scales): Procrustes onto an iterated mean shape
        zc = z - cent[:, None]
        shape = zc[0]
        for _ in range(5):
            al = frame_factor(shape, zc)
            shape = (wt * np.conj(al)) @ zc / float(wt @ np.abs(al) ** 2)
    else:
        al = np.asarray(start, complex)
    wc = wt * cent

    def pivot_given(al):
        # p and Σ|α|² given the frame factors (None when they do not turn)
        a_ = wt @ al
        a2 = float(wt @ (al.real ** 2 + al.imag ** 2))
        den = a2 - abs(a_) ** 2
        if den < 1e-14 * a2:
            return None, a2
        return (a2 * wc.sum() - a_ * (np.conj(al) @ wc)) / den, a2

    p = None
    history = []
    for _ in range(iterations):
        p_new, a2 = pivot_given(al)
        if p_new is None:
            return None, al, None
        history.append(p_new)
        if len(history) == 3:
            # the alternation converges linearly (slowly when the turn is small): one
            # Aitken step on the complex pivot sequence jumps to its limit
            d1, d2 = history[1] - history[0], history[2] - history[1]
            if abs(d2 - d1) > 1e-300 and abs(d2) < abs(d1):
                p_new = history[2] - d2 * d2 / (d2 - d1)
            history = []
        w = (wt * np.conj(al)) @ (z - p_new) / a2
        al = frame_factor(w, z - p_new)
        done = p is not None and abs(p_new - p) < tol * scale
        p = p_new
        if done:
            break
    p, a2 = pivot_given(al)
    if p is None:
        return None, al, None
    w = (wt * np.conj(al)) @ (z - p) / a2
    return p, al, w


def _angles_and_spread(alpha: np.ndarray, weights: np.ndarray | None = None):
    wt = np.ones(len(alpha)) if weights is None else np.asarray(weights, float)
    wt = wt / max(wt.sum(), 1e-300)
    u = alpha / np.maximum(np.abs(alpha), 1e-300)
    return np.unwrap(np.angle(u / u[0])), float(1 - abs(np.sum(wt * u)) ** 2)


#: robust losses of the joint fit (scipy.optimize.least_squares' names), "linear" = none
LOSSES = ("soft_l1", "huber", "linear")
#: the robust loss's scale, in units of the median per-frame residual (the fit's own
#: noise level): frames up to about this far off count fully
ROBUST_SCALE = 2.5
#: a frame whose residual exceeds this many median per-frame residuals is flagged
OUTLIER_FACTOR = 5.0


def _frame_rms(z, p, alpha, w):
    return np.sqrt(np.mean(np.abs(z - p - alpha[:, None] * w[None, :]) ** 2, axis=1))


def _spikes(c: np.ndarray, half: int = 2) -> np.ndarray:
    """Frames where the complex trajectory ``c`` leaves its running median (window
    2 ``half`` + 1) by more than OUTLIER_FACTOR x the median such departure."""
    from scipy.ndimage import median_filter

    if len(c) < 2 * half + 2:
        return np.zeros(len(c), bool)
    smooth = (median_filter(c.real, 2 * half + 1, mode="nearest")
              + 1j * median_filter(c.imag, 2 * half + 1, mode="nearest"))
    d = np.abs(c - smooth)
    med = float(np.median(d))
    return d > OUTLIER_FACTOR * med if med > 0 else np.zeros(len(c), bool)


def foreshortens(a_prime: np.ndarray) -> bool:
    """Does A's size vary in B's frame more than noise explains?  (``a_prime``
    ``(V, n, 2)``, complete frames.)

    Free motion of A' fitted two ways, each frame a rigid motion or a similarity of
    A's mean shape (Procrustes); the similarity's V - 1 extra scales are kept when
    they pay for themselves by the Bayesian information criterion, the noise variance
    the larger of the similarity fit's residual variance and the frame-to-frame
    jitter (:func:`track_noise`) of the vertices about their centroid.  A part
    turning out of the image plane shortens (landmark tracks of a person do, by
    0.2-5x here); a rigid 2-D scene does not.
    """
    z = _as_complex(a_prime)
    T, n = z.shape
    if T < 4:
        return False
    zc = z - z.mean(axis=1, keepdims=True)
    shape = zc[0]
    for _ in range(5):
        al = zc @ np.conj(shape) / max(float(np.vdot(shape, shape).real), 1e-300)
        shape = np.conj(al) @ zc / float(np.sum(np.abs(al) ** 2))
    al = zc @ np.conj(shape) / max(float(np.vdot(shape, shape).real), 1e-300)
    rss_sim = float(np.sum(np.abs(zc - al[:, None] * shape) ** 2))
    # the rigid fit at the same shape, best scale overall: the scales' spread costs
    energy = float(np.vdot(shape, shape).real)
    mag = np.abs(al)
    rss_rigid = rss_sim + energy * float(np.sum((mag - mag.mean()) ** 2))
    dof = max(2 * n * T - (4 * T + 2 * n), 1)
    # jitter of the centred vertices: a glitch that moves the whole part (a tracker's
    # jump) says nothing about its size
    noise2 = max(rss_sim / dof, track_noise(zc) ** 2,
                 1e-18 * float(np.mean(np.abs(zc) ** 2)))
    return (rss_rigid - rss_sim) / noise2 > (T - 1) * math.log(2 * n * T)


def robust_rotation_fit(a_prime: np.ndarray, loss: str = "soft_l1", iterations: int = 4,
                        motion: str = "rigid"):
    """:func:`_fit_about_pivot` (the joint model's least-squares fit) under a robust
    loss, by iteratively re-weighted least squares over frames (issue 12 item 3: tracker glitches).

    A real tracker jumps: in a few frames a feature is tens of pixels off.  Under the
    squared loss such a frame drags the pivot; the robust loss ρ of
    scipy.optimize.least_squares (``soft_l1``: ρ(r²) = 2 f² (sqrt(1 + r²/f²) - 1),
    ``huber``) counts a frame's residual r_t quadratically up to the scale f and about
    linearly beyond.  IRLS: each frame's weight is ρ'(r_t²) = (1 + r_t²/f²)^-1/2
    (soft_l1) or min(1, f / r_t) (huber), the weighted fit is redone, and so on.  The
    scale is the data's own: f = ROBUST_SCALE x the median per-frame residual of the
    current fit (RMS over the vertices), so it follows the noise and the pixel scale.
    The first fit leaves out the frames where A's centroid jumps off its running median
    (:func:`_spikes`), so that a glitch cannot drag a poorly conditioned pivot (a small
    turn) far enough to hide among the residuals; the later rounds weigh every frame.
    ``loss="linear"`` is the plain fit.  ``motion``: ``"rigid"``, ``"similarity"``
    (``scaled`` in :func:`_fit_about_pivot`) or ``"auto"``: the
    similarity model when A's size in B's frame varies (:func:`foreshortens`).

    Returns ``(pivot, theta, spread, weights (V,), outliers (V,) bool, scales (V,))``:
    the frames whose residual passes OUTLIER_FACTOR x the median are flagged, and the
    fit is redone without them (their weight 0); ``scales`` are |α_t| (1 when rigid).
    """
    if loss not in LOSSES:
        raise ValueError(f"loss must be one of {LOSSES}, got {loss!r}")
    if motion not in MOTIONS:
        raise ValueError(f"motion must be one of {MOTIONS}, got {motion!r}")
    if motion == "auto":
        motion = "similarity" if foreshortens(a_prime) else "rigid"
    scaled = motion == "similarity"
    z = _as_complex(a_prime)
    n_frames = len(z)
    weights = np.ones(n_frames)
    none = np.zeros(n_frames, bool)

    def pack(p, alpha, weights, outliers):
        theta, spread = _angles_and_spread(alpha, weights)
        if p is None:
            return None, theta, spread, weights, outliers, np.abs(alpha)
        return (np.array([p.real, p.imag]), theta, spread, weights, outliers,
                np.abs(alpha) if scaled else np.ones(n_frames))

    if loss == "linear" or n_frames < 4:
        p, alpha, w = _fit_about_pivot(z, None, scaled)
        return pack(p, alpha, weights, none)
    # start without the frames where A' jumps away from its neighbours and back (a
    # glitch): a poorly conditioned pivot (a small turn) would otherwise follow the
    # glitches so far that no frame's residual stands out
    spikes = _spikes(z.mean(axis=1))
    p, alpha, w = _fit_about_pivot(z, np.where(spikes, 0.0, 1.0) if (~spikes).sum() >= 3
                                   else None, scaled)
    if p is None:
        spikes = none
        p, alpha, w = _fit_about_pivot(z, None, scaled)
    if p is None:
        return pack(p, alpha, weights, none)
    # frames that fit was not made to explain and does not: out for good
    r = _frame_rms(z, p, alpha, w)
    med = float(np.median(r[~spikes])) if (~spikes).any() else 0.0
    held = r > OUTLIER_FACTOR * med if med > 0 else none
    for _ in range(iterations):
        f = ROBUST_SCALE * float(np.median(r[~held]))
        if not f > 1e-12 * (1 + abs(p)):
            break                                            # exact data: nothing to weigh
        new = (1 / np.sqrt(1 + (r / f) ** 2)) if loss == "soft_l1" else np.minimum(1, f / r)
        new = np.where(held, 0.0, new)
        if np.max(np.abs(new - weights)) < 0.02:
            break
        weights = new
        # the rounds only steer the weights: a loose tolerance; the last fit is exact
        p_new, a_new, w_new = _fit_about_pivot(z, weights, scaled, tol=1e-6, start=alpha)
        if p_new is None:
            break
        p, alpha, w = p_new, a_new, w_new
        r = _frame_rms(z, p, alpha, w)
    med = float(np.median(r[~held])) if (~held).any() else 0.0
    outliers = held | (r > OUTLIER_FACTOR * med) if med > 0 else held
    if outliers.any() and (~outliers).sum() >= 3:
        # a flagged frame is a glitch, not a noisy sample: it leaves the fit entirely
        weights = np.where(outliers, 0.0, weights)
    p_new, a_new, w_new = _fit_about_pivot(z, weights, scaled, start=alpha)
    if p_new is not None:
        p, alpha, w = p_new, a_new, w_new
    return pack(p, alpha, weights, outliers)


def refine_frame1_pose(b1: np.ndarray, a1: np.ndarray, b_shape: np.ndarray,
                       pivot: np.ndarray, a_shape: np.ndarray, angle: float,
                       iterations: int = 50, tol: float = 1e-12) -> np.ndarray:
    """Re-locate B's frame-1 pose from *both* features' frame-1 vertices.

    The pivot is known relative to B's (denoised) shape ``b_shape``; what limits it is
    where B sat at frame 1, which B's own noisy frame-1 vertices ``b1`` give only to
    about sigma/sqrt(n_B).  A's frame-1 vertices ``a1`` carry the same information
    through the joint: A is rigid (``a_shape`` about the pivot, at ``angle``), so its
    vertices say where the pivot was.  Fits one similarity (beta, gamma) and A's angle
    phi to ``b1 ~ beta s + gamma`` and ``a1 ~ beta (p + e^{i phi} w) + gamma`` by
    alternating closed-form steps, and returns the pivot in the refitted frame-1
    coordinates, ``beta p + gamma``.  (This is the frame-1 block of the full
    likelihood, :func:`fit_rigid_pair`, with the shapes held.)  All inputs are in B's
    frame-1 coordinates; ``b1``/``a1`` ``(n, 2)``, shapes complex-able ``(n, 2)``.
    """
    s = _as_complex(b_shape)
    w = _as_complex(a_shape)
    p = complex(pivot[0], pivot[1])
    obs = np.concatenate([_as_complex(b1), _as_complex(a1)])
    co = obs.mean()
    phi = float(angle)
    beta, gamma = 1.0 + 0j, 0j
    for _ in range(iterations):
        pts = np.concatenate([s, p + np.exp(1j * phi) * w])
        cp = pts.mean()
        beta = np.vdot(pts - cp, obs - co) / np.vdot(pts - cp, pts - cp)
        gamma = co - beta * cp
        rot = np.sum(np.conj(beta * w) * (obs[len(s):] - gamma - beta * p))
        new_phi = float(np.angle(rot))
        done = abs(new_phi - phi) < tol
        phi = new_phi
        if done:
            break
    q = beta * p + gamma
    return np.array([q.real, q.imag])


def windowed_static_pivots(a_prime: np.ndarray, valid: np.ndarray, theta: np.ndarray,
                           interval: int, stride: int = 1):
    """Per-interval pivots of the joint model, for display (Figure 7-4's scatter).

    Uses the joint fit's rotations θ_t (one per valid frame, ``theta``) and, for each
    window [t, t+Δ], the closed-form pivot given the rotations (see
    :func:`_fit_about_pivot`), from running sums.  Returns
    ``(starts, estimates (K, 2), weights (K,), spans (K,))``: the weight is the
    window's circular spread 1 - |ū|^2 (the pivot's information is proportional to
    it) and the span its rotation range max θ - min θ.
    """
    F = len(valid)
    u = np.zeros(F, complex)
    c = np.zeros(F, complex)
    th = np.full(F, np.nan)
    u[valid] = np.exp(1j * theta)
    c[valid] = _as_complex(a_prime[valid]).mean(axis=1)
    th[valid] = theta

    def window_sum(x):
        cs = np.concatenate([[0], np.cumsum(x)])
        return cs[starts + interval + 1] - cs[starts]

    starts = np.arange(0, F - interval, max(int(stride), 1))
    if len(starts) == 0:
        return starts, np.zeros((0, 2)), np.zeros(0), np.zeros(0)
    count = window_sum(valid.astype(float))
    safe = np.maximum(count, 1)
    ubar = window_sum(u) / safe
    cbar = window_sum(c) / safe
    abar = window_sum(np.conj(u) * c) / safe
    spread = 1 - np.abs(ubar) ** 2
    keep = (count >= 3) & (spread > 1e-12)
    p = (cbar - ubar * abar) / np.where(keep, spread, 1.0)
    windows = starts[:, None] + np.arange(interval + 1)[None, :]
    spans = np.nanmax(th[windows], axis=1) - np.nanmin(th[windows], axis=1) if keep.any() \
        else np.zeros(len(starts))
    return (starts[keep], _as_real(p[keep]), spread[keep], np.asarray(spans)[keep])


# ------------------------------------------------------- maximum likelihood (ours, slow)


def _pair_model_terms(za, zb, s, alpha, tau, p, w, theta):
    """Residuals and Jacobians of the rigid pair model, split per frame.

    The full likelihood of a pair under "A rotates about a static pivot on B".
    Observations: B's and A's vertices ``zb`` ``(T, n_B)`` and ``za`` ``(T, n_A)``
    (complex) in T frames.  Unknowns: B's shape ``s`` at its frame-1 pose (n_B
    points), B's similarity pose per frame (world = alpha_t x + tau_t, complex), the
    pivot ``p``, A's shape ``w`` about the pivot, and A's angle per frame ``theta``.
    Residuals (pixels)::

        B_t,i - (alpha_t s_i + tau_t)
        A_t,i - (alpha_t (p + e^{i theta_t} w_i) + tau_t)

    Returns ``(r (T, R), J_local (T, R, 5), J_global (T, R, G))`` with residual rows
    ``[B vertices (re, im)..., A vertices (re, im)...]`` per frame, local columns
    ``[Re alpha, Im alpha, Re tau, Im tau, theta]`` of that frame and global columns
    ``[s (2 n_B), p (2), w (2 n_A)]``.
    """
    T, na = za.shape
    nb = zb.shape[1]
    rot = np.exp(1j * theta)[:, None]
    q = p + rot * w[None, :]                                    # A in B's frame
    fb = alpha[:, None] * s[None, :] + tau[:, None]
    fa = alpha[:, None] * q + tau[:, None]
    res = np.concatenate([zb - fb, za - fa], axis=1)            # (T, nb + na) complex
    R, G = 2 * (nb + na), 2 * (nb + 1 + na)

    def real_rows(d):                                           # complex (T, m) -> (T, 2m)
        return np.stack([d.real, d.imag], -1).reshape(d.shape[0], -1)

    one = np.ones((T, nb + na), complex)
    pts = np.concatenate([np.broadcast_to(s, (T, nb)), q], axis=1)
    jl = np.zeros((T, R, 5))
    jl[:, :, 0] = -real_rows(pts)
    jl[:, :, 1] = -real_rows(1j * pts)
    jl[:, :, 2] = -real_rows(one)
    jl[:, :, 3] = -real_rows(1j * one)
    jl[:, 2 * nb:, 4] = -real_rows(alpha[:, None] * 1j * rot * w[None, :])
    jg = np.zeros((T, R, G))
    ib = np.arange(nb)
    # B vertex i depends on s_i through alpha
    jg[:, 2 * ib, 2 * ib] = -alpha.real[:, None]
    jg[:, 2 * ib + 1, 2 * ib] = -alpha.imag[:, None]
    jg[:, 2 * ib, 2 * ib + 1] = alpha.imag[:, None]
    jg[:, 2 * ib + 1, 2 * ib + 1] = -alpha.real[:, None]
    ia = np.arange(na)
    ra = 2 * nb + 2 * ia
    op, ow = 2 * nb, 2 * nb + 2
    jg[:, ra, op] = -alpha.real[:, None]
    jg[:, ra + 1, op] = -alpha.imag[:, None]
    jg[:, ra, op + 1] = alpha.imag[:, None]
    jg[:, ra + 1, op + 1] = -alpha.real[:, None]
    ar = alpha[:, None] * rot * np.ones((1, na))
    jg[:, ra, ow + 2 * ia] = -ar.real
    jg[:, ra + 1, ow + 2 * ia] = -ar.imag
    jg[:, ra, ow + 2 * ia + 1] = ar.imag
    jg[:, ra + 1, ow + 2 * ia + 1] = -ar.real
    return real_rows(res), jl, jg


def fit_rigid_pair(za, zb, s, alpha, tau, p, w, theta, ref_pos: int = 0,
                   iterations: int = 30, tol: float = 1e-10, pivot_tol: float = 1e-7):
    """Levenberg-Marquardt on the rigid pair model (:func:`_pair_model_terms`) by Schur
    complement.

    Each frame's five local parameters (B's similarity pose and A's angle) couple only
    to the shared ones (B's shape, the pivot, A's shape), so the normal equations are
    solved by eliminating the 5x5 per-frame blocks (batched) and solving the small
    shared system: O(frames) work per iteration, the same minimum as
    scipy.optimize.least_squares on the sparse Jacobian, much faster.  The gauge:
    alpha = 1, tau = 0 at ``ref_pos`` (B's frame 1, so that the pivot comes out in
    B's frame-1 coordinates) and theta = 0 at the first frame.  Stops when the cost decreases by less than ``tol``
    (relative) or the pivot moves less than ``pivot_tol`` pixels in a step.  Complex
    arrays in, the fitted ones out.
    """
    T = len(alpha)
    free = np.ones((T, 5), bool)
    free[ref_pos, :4] = False
    free[0, 4] = False
    lam = 1e-3

    def unpack_global(x):
        nb = len(s)
        return (x[0:2 * nb:2] + 1j * x[1:2 * nb:2], complex(x[2 * nb], x[2 * nb + 1]),
                x[2 * nb + 2::2] + 1j * x[2 * nb + 3::2])

    def cost_of(r):
        return float(np.sum(r ** 2))

    r, jl, jg = _pair_model_terms(za, zb, s, alpha, tau, p, w, theta)
    cost = cost_of(r)
    for _ in range(iterations):
        jl = jl * free[:, None, :]                                # fixed params: no effect
        jlt = np.swapaxes(jl, 1, 2)
        U = jlt @ jl                                              # (T, 5, 5)
        W = jlt @ jg                                              # (T, 5, G)
        jg_flat = jg.reshape(-1, jg.shape[2])
        V = jg_flat.T @ jg_flat
        el = -(jlt @ r[:, :, None])[:, :, 0]
        eg = -(jg_flat.T @ r.ravel())
        improved = False
        for _try in range(10):
            Ud = U + lam * (np.einsum("tii->ti", U)[:, :, None] * np.eye(5) + np.eye(5) * 1e-12)
            Ud[~free] = 0
            Ud[np.nonzero(~free)[0], np.nonzero(~free)[1], np.nonzero(~free)[1]] = 1.0
            Vd = V + lam * np.diag(np.diag(V)) + 1e-12 * np.eye(len(V))
            Uinv = np.linalg.inv(Ud)
            UW = Uinv @ W                                         # (T, 5, G)
            G = W.shape[2]
            UW_flat = np.ascontiguousarray(UW).reshape(-1, G)
            S = Vd - W.reshape(-1, G).T @ UW_flat
            rhs = eg - UW_flat.T @ el.ravel()
            dg = np.linalg.solve(S, rhs)
            dl = (Uinv @ el[:, :, None])[:, :, 0] - UW @ dg
            dl = dl * free
            ds, dp, dw = unpack_global(dg)
            cand = (s + ds, alpha + dl[:, 0] + 1j * dl[:, 1], tau + dl[:, 2] + 1j * dl[:, 3],
                    p + dp, w + dw, theta + dl[:, 4])
            r2, jl2, jg2 = _pair_model_terms(za, zb, *cand)
            c2 = cost_of(r2)
            if c2 <= cost:
                improved = True
                s, alpha, tau, p, w, theta = cand
                # converged when the cost stalls or the pivot stops moving (pixels)
                done = cost - c2 <= tol * max(cost, 1e-300) or abs(dp) < pivot_tol
                r, jl, jg, cost = r2, jl2, jg2, c2
                lam = max(lam / 5, 1e-9)
                break
            lam *= 10
        if not improved or done:
            break
    return s, alpha, tau, p, w, theta


def maximum_likelihood_pivot(a: np.ndarray, b: np.ndarray, valid: np.ndarray, ref: int,
                             initial_pivot: np.ndarray, b_transforms: FrameTransforms):
    """Refine a pivot by the full maximum-likelihood fit of the rigid pair model.

    Starts from ``initial_pivot`` (the joint least-squares fit) and B's similarity
    transforms, and minimises every vertex residual of both features over B's shape,
    B's pose per frame, A's shape and angle per frame and the pivot, by
    :func:`fit_rigid_pair`.  Unlike the other methods, A's vertices at frame 1 also inform B's frame-1 pose through
    the pivot, so it can beat the σ/sqrt(n_B) floor of methods that take B's frame-1
    pose from B alone.  Uses the frames where both features are usable, plus B's
    reference frame.  Returns the pivot ``(2,)``.
    """
    frames = np.flatnonzero(valid | (np.arange(len(valid)) == ref))
    frames = frames[np.isfinite(a[frames]).all(axis=(1, 2))]  # A needed in every frame
    if ref not in frames:
        # A is missing at B's frame 1: keep B's frame 1 with A's nearest frame's data
        # out of the fit; fall back to the initial pivot.
        return np.asarray(initial_pivot, float)
    ref_pos = int(np.flatnonzero(frames == ref)[0])
    za, zb = _as_complex(a[frames]), _as_complex(b[frames])
    inv = b_transforms.inverse()[frames]                      # frame-1 -> world at t
    alpha = inv[:, 1, 0] * 1j + inv[:, 0, 0]
    tau = inv[:, 0, 2] + 1j * inv[:, 1, 2]
    # the gauge: B's frame-1 coordinates are world coordinates at B's frame 1
    alpha[ref_pos], tau[ref_pos] = 1.0, 0.0
    s = _as_complex(b_transforms.reference)
    p = complex(*initial_pivot)
    a_prime = (za - tau[:, None]) / alpha[:, None]
    u = np.sum(np.conj(a_prime[0] - p) * (a_prime - p), axis=1)
    u = u / np.maximum(np.abs(u), 1e-300)
    w = (np.conj(u)[:, None] * (a_prime - p)).mean(axis=0)
    u = np.sum(np.conj(w) * (a_prime - p), axis=1)
    theta = np.unwrap(np.angle(u))
    theta = theta - theta[0]
    w = w * np.exp(1j * np.angle(u[0]))
    s, alpha, tau, p, w, theta = fit_rigid_pair(za, zb, s, alpha, tau, p, w, theta, ref_pos)
    return np.array([p.real, p.imag])


# ----------------------------------------------------------------------------- the API


@dataclass(frozen=True, eq=False)
class PivotEstimate:
    """The result of :func:`estimate_pivot`.

    ``pivot`` is A's static pivot about B in B's frame-1 coordinates; ``estimates``
    ``(K, 2)``, ``weights`` and ``angles`` (radians; interval rotation, or for
    ``joint_least_squares`` the window's rotation span) are the per-interval results
    (finite ones only) and ``starts`` their first frames (indices into the Tracks).
    ``reference_index`` is B's frame 1.  ``reliable`` is False, with ``note`` saying
    why, when the pivot is not determined by the data (then ``pivot`` is only a
    placeholder near the features).  ``a_prime``/``valid``: A in B's frame-1
    coordinates and the frames used.
    """

    pivot: np.ndarray
    method: str
    estimates: np.ndarray
    weights: np.ndarray
    angles: np.ndarray
    starts: np.ndarray
    reliable: bool
    note: str
    reference_index: int
    rotation_span: float
    a_prime: np.ndarray = field(repr=False, default=None)
    valid: np.ndarray = field(repr=False, default=None)
    transforms: FrameTransforms | None = field(repr=False, default=None)
    #: frame indices (into the Tracks) the robust fit flagged as glitches
    outliers: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))


def _placeholder_pivot(a_ref: np.ndarray | None, b_ref: np.ndarray) -> np.ndarray:
    """A finite stand-in pivot for unreliable results: the centre of the overlap.

    The centroid of A' ∩ B at frame 1 if they intersect, else the midpoint of their
    vertex centroids (B's alone if A' is unknown).
    """
    import shapely

    b_ok = np.isfinite(b_ref).all()
    if a_ref is None or not np.isfinite(a_ref).all():
        return np.nanmean(b_ref, axis=0) if b_ok else np.zeros(2)
    if not b_ok:
        return a_ref.mean(axis=0)
    pa, pb = shapely.make_valid(shapely.Polygon(a_ref)), shapely.make_valid(shapely.Polygon(b_ref))
    inter = pa.intersection(pb)
    if not inter.is_empty and inter.area > 0:
        c = inter.centroid
        return np.array([c.x, c.y])
    return (a_ref.mean(axis=0) + b_ref.mean(axis=0)) / 2


def estimate_pivot(a: np.ndarray, b: np.ndarray, method: str = DEFAULT_METHOD,
                   interval: int = 25, stride: int = 1, weighting: str = "half_angle",
                   min_rotation: float = 0.05, feature: str = "A", about: str = "B",
                   b_transforms: FrameTransforms | None = None,
                   usable_a: np.ndarray | None = None,
                   refine_frame1: bool = True, loss: str = "soft_l1",
                   motion: str = "auto") -> PivotEstimate:
    """The static pivot of feature A about feature B, in B's frame-1 coordinates (7.2).

    ``a``, ``b``: ``(frames, vertices, 2)`` polygons of A and B on the same frames (NaN
    where not visible).  ``method`` is one of :data:`METHODS` (module docstring);
    ``interval`` Δ, ``stride`` the step between interval starts, ``weighting`` one of
    :data:`WEIGHTINGS` (eq. 7.11, docs/thesis.md item 1; ignored by
    ``joint_least_squares``, which fits every frame and is unweighted).
    ``b_transforms`` may pass B's precomputed :func:`feature_frame_transforms` (of the
    method's mapping, :data:`METHOD_MAPPING`), ``usable_a`` A's :func:`check_feature`
    mask; ``feature``/``about`` name A and B in messages.  ``refine_frame1``
    (``joint_least_squares`` and ``maximum_likelihood``): re-locate B's frame-1 pose
    from both features' frame-1 vertices (:func:`refine_frame1_pose`); the
    per-interval estimates are not refined.  ``loss`` (those two methods): the joint
    fit's robust loss over frames (:func:`robust_rotation_fit`; ``"linear"`` = plain
    least squares); the frames it flags are returned as ``outliers``.  ``motion``
    (those two methods): A's motion about the pivot, ``"rigid"``, ``"similarity"``
    (a turn and a scale: foreshortening) or ``"auto"`` (per pair, by BIC).

    Degenerate input:

    * fewer than 3 vertices, or collinear in every visible frame (either feature):
      :class:`InputDataError` naming the feature;
    * frames where either feature is missing (a NaN vertex) or collinear: skipped;
    * no usable interval (fewer co-visible frames than Δ + 1, a feature never seen):
      ``reliable=False``, note says so (for ``joint_least_squares``: fewer than 3
      co-visible frames);
    * no rotation (pure translation or scale: every |θ| < ANGLE_EPS) or less than
      ``min_rotation`` radians of it (largest interval |θ|, or for
      ``joint_least_squares`` the range of θ_t): ``reliable=False``; the pivot is then
      the frame-1 overlap's centre, a placeholder.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if weighting not in WEIGHTINGS:
        raise ValueError(f"weighting must be one of {WEIGHTINGS}, got {weighting!r}")
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.shape[0] != b.shape[0]:
        raise InputDataError(f"features {feature!r} and {about!r} have {a.shape[0]} and "
                             f"{b.shape[0]} frames; they must share the Tracks' frames")
    usable_a = check_feature(a, feature) if usable_a is None else usable_a
    mapping = METHOD_MAPPING[method]
    if b_transforms is None or b_transforms.mapping != mapping:
        b_transforms = feature_frame_transforms(b, mapping, name=about)
    a_prime, valid = relative_motion(a, b_transforms, usable_a)
    ref = b_transforms.reference_index
    b_ref = b_transforms.reference
    a_ref = frame1_polygon(a_prime, valid, ref)
    empty = np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(0, np.int64)

    outliers = np.zeros(0, np.int64)

    def result(pivot, estimates, weights, angles, starts, reliable, note, span):
        if pivot is None:
            pivot = _placeholder_pivot(a_ref, b_ref)
            reliable = False
        return PivotEstimate(np.asarray(pivot, float), method, estimates, weights,
                             angles, starts, reliable, note, ref, float(span), a_prime,
                             valid, b_transforms, outliers)

    n_valid = int(valid.sum())
    # Work in coordinates centred near the features: the SVD systems of algorithm 1
    # mix unit columns with pixel coordinates, so a far origin costs accuracy.
    origin = a_ref.mean(axis=0) if a_ref is not None else np.zeros(2)
    ap = a_prime - origin

    if method in ("joint_least_squares", "maximum_likelihood"):
        if n_valid < 3:
            return result(None, *empty, False,
                          f"{feature!r} and {about!r} are both usable in only {n_valid} "
                          "frames; at least 3 are needed", 0.0)
        pivot, theta, spread, frame_w, flagged, scales = robust_rotation_fit(
            ap[valid], loss, motion=motion)
        outliers = np.flatnonzero(valid)[flagged]
        span = float(theta.max() - theta.min()) if len(theta) else 0.0
        starts, est, w, spans = windowed_static_pivots(ap, valid, theta, interval, stride)
        est = est + origin
        if pivot is None:
            return result(None, est, w, spans, starts, False,
                          f"{feature!r} does not rotate relative to {about!r} (pure "
                          "translation or scale): the pivot is undefined", span)
        pivot = pivot + origin
        if refine_frame1 and valid[ref]:
            # A's shape about the pivot, at the fit's angle of frame 1 (= B's frame 1)
            frames_v = np.flatnonzero(valid)
            u = np.exp(1j * theta)
            u = u * scales
            a_shape = (frame_w[:, None] * np.conj(u)[:, None]
                       * (_as_complex(a_prime[valid]) - complex(*pivot))).sum(axis=0) \
                / np.sum(frame_w * np.abs(u) ** 2)
            at_ref = np.searchsorted(frames_v, ref)
            # A's shape at frame 1's scale (1 for the rigid model)
            pivot = refine_frame1_pose(b[ref], a[ref], b_ref, pivot,
                                       _as_real(a_shape * scales[at_ref]),
                                       float(theta[at_ref]))
        if method == "maximum_likelihood":
            pivot = maximum_likelihood_pivot(a, b, valid, ref, pivot, b_transforms)
        reliable = span >= min_rotation
        note = "" if reliable else (
            f"{feature!r} rotates only {math.degrees(span):.2f} degrees relative to "
            f"{about!r} (below min_rotation): the pivot is poorly determined")
        return result(pivot, est, w, spans, starts, reliable, note, span)

    samples = 2 if method in ("affine_svd", "motion_field") else 3
    idx = interval_samples(valid, interval, stride, samples)
    if len(idx) == 0:
        return result(None, *empty, False,
                      f"{feature!r} and {about!r} are both usable in {n_valid} frames: "
                      f"no interval of {interval} frames fits (need interval + 1 "
                      "co-visible frame pairs)", 0.0)
    starts = idx[:, 0]
    x, y = ap[idx[:, 0]], ap[idx[:, -1]]
    pivots_alg1, theta = affine_svd_intervals(x, y)
    span = float(np.nanmax(np.abs(theta))) if np.isfinite(theta).any() else 0.0
    no_rotation_note = (f"{feature!r} does not rotate relative to {about!r} (pure "
                        "translation or scale): the pivot is undefined")

    if method in ("affine_svd", "motion_field"):
        if method == "affine_svd":
            est = pivots_alg1
        else:
            est = motion_field_intervals(x, y, valid=np.abs(np.nan_to_num(theta)) >= ANGLE_EPS)
        w = rotation_weights(theta, weighting)
        keep = np.isfinite(est).all(axis=1) & (w > 0)
        pivot = weighted_mean_pivot(est[keep], w[keep])
        est, w, ang, starts = est[keep] + origin, w[keep], theta[keep], starts[keep]
        if pivot is None:
            return result(None, est, w, ang, starts, False, no_rotation_note, span)
        pivot = pivot + origin
    else:
        p0, p1, p2 = ap[idx[:, 0]], ap[idx[:, 1]], ap[idx[:, 2]]
        normals, offsets, vtheta = chord_bisectors(p0, p1, p2)
        vw = rotation_weights(vtheta, weighting)              # (K, n)
        lo, size = accumulator_bounds(ap[valid][:1], b_ref - origin)
        centres = circle_centres(normals, offsets)
        ok = np.isfinite(centres).all(axis=-1) & (vw > 0)
        if method == "circle_hough":
            radii = np.linalg.norm(p1 - centres, axis=-1)     # the true radius
            pivot = circle_hough_pivot(centres[ok], radii[ok], vw[ok], lo, size)
            # per interval: the vote-weighted mean of the vertices' circle centres
            wk = np.where(ok, vw, 0.0)
            tot = wk.sum(axis=1)
            est = np.einsum("kn,kni->ki", wk, np.nan_to_num(centres)) / np.where(
                tot > 0, tot, 1.0)[:, None]
        else:
            lw = np.repeat(vw[..., None], 2, axis=-1)
            pivot = bisector_hough_pivot(normals.reshape(-1, 2), offsets.reshape(-1),
                                         lw.reshape(-1), lo, size)
            # per interval: the weighted least-squares intersection of its bisectors
            use = np.isfinite(normals).all(axis=-1) & (lw > 0)
            nk = np.where(use[..., None], normals, 0.0).reshape(len(idx), -1, 2)
            ck = np.where(use, offsets, 0.0).reshape(len(idx), -1)
            wk = np.where(use, lw, 0.0).reshape(len(idx), -1)
            est = lines_intersection(nk, ck, wk)
            tot = np.where(ok, vw, 0.0).sum(axis=1)
        per_w = tot / np.maximum(ok.sum(axis=1), 1)
        n_ok = ok.sum(axis=1)
        per_theta = np.where(ok, np.nan_to_num(vtheta), 0.0).sum(axis=1) / np.maximum(n_ok, 1)
        keep = np.isfinite(est).all(axis=1) & (per_w > 0)
        est, w, ang, starts = est[keep] + origin, per_w[keep], per_theta[keep], starts[keep]
        if pivot is None:
            return result(None, est, w, ang, starts, False,
                          no_rotation_note if not ok.any() else
                          "no vote fell near the features", span)
        pivot = pivot + origin
    reliable = span >= min_rotation
    note = "" if reliable else (
        f"{feature!r} rotates at most {math.degrees(span):.2f} degrees per interval "
        f"relative to {about!r} (below min_rotation): the pivot is poorly determined")
    return result(pivot, est, w, ang, starts, reliable, note, span)


# ----------------------------------------------------------------------------- quality


@dataclass(frozen=True)
class QualityTerms:
    """The terms of eq. 7.22-7.24 (docs/thesis.md item 9), all in pixels except Q."""

    r1: float
    r2: float
    outside: float
    quality: float
    #: (frames, 2) the joint's world position per frame, ½(p_A(t) + p_B(t)); NaN unused
    world_pivot: np.ndarray = field(repr=False, default=None)


def polygon_geometries(polygons: np.ndarray, usable: np.ndarray | None = None):
    """shapely polygons per frame (None where unusable), made valid if self-crossing."""
    import shapely

    polygons = np.asarray(polygons, dtype=np.float64)
    usable = np.isfinite(polygons).all(axis=(1, 2)) if usable is None else usable
    out = np.full(len(polygons), None, dtype=object)
    if usable.any():
        geoms = shapely.polygons(polygons[usable])
        bad = ~shapely.is_valid(geoms)
        if bad.any():
            geoms[bad] = shapely.make_valid(geoms[bad])
        out[usable] = geoms
    return out


def pair_intersections(geoms_a: np.ndarray, geoms_b: np.ndarray) -> np.ndarray:
    """Per-frame intersection A_t ∩ B_t (None where either is missing)."""
    import shapely

    both = np.array([ga is not None and gb is not None for ga, gb in zip(geoms_a, geoms_b)],
                    dtype=bool)
    out = np.full(len(geoms_a), None, dtype=object)
    if both.any():
        out[both] = shapely.intersection(geoms_a[both], geoms_b[both])
    return out


def rotation_residual(a_prime: np.ndarray, valid: np.ndarray, pivot: np.ndarray) -> float:
    """r1 (eq. 7.22): mean residual of a best-fit rotation about the static pivot.

    For each pair of consecutive usable frames, the rotation about ``pivot`` that best
    takes A'_t onto A'_{t-1} is fitted (closed form), and the mean vertex distance left
    over is taken; r1 is its mean over frame pairs (pixels).  NaN if no consecutive
    pair is usable.
    """
    z = _as_complex(a_prime) - complex(pivot[0], pivot[1])
    pairs = np.flatnonzero(valid[1:] & valid[:-1]) + 1
    if len(pairs) == 0:
        return float("nan")
    cur, prev = z[pairs], z[pairs - 1]
    u = np.sum(np.conj(cur) * prev, axis=1)
    u = np.where(np.abs(u) > 0, u / np.maximum(np.abs(u), 1e-300), 1.0)
    return float(np.mean(np.abs(prev - u[:, None] * cur)))


def pivot_quality_terms(a: np.ndarray, b: np.ndarray, pivot_ab: np.ndarray,
                        pivot_ba: np.ndarray | None, k: float = 0.1,
                        mapping: str = "affine",
                        a_transforms: FrameTransforms | None = None,
                        b_transforms: FrameTransforms | None = None,
                        intersections: np.ndarray | None = None,
                        geoms_a: np.ndarray | None = None,
                        geoms_b: np.ndarray | None = None,
                        names: tuple[str, str] = ("A", "B")) -> QualityTerms:
    """Quality of A's pivot about B: r1, r2, Φ and Q (eq. 7.22-7.24, docs/thesis.md item 9).

    * r1: :func:`rotation_residual` of A' (A in B's frame by ``mapping``, eq. 7.1)
      about ``pivot_ab`` between consecutive frames;
    * r2: the mean distance between the world positions of "A about B",
      p_A(t) = F_B(t) pivot_ab, and of "B about A", p_B(t) = F_A(t) pivot_ba (eq. 7.23);
      with ``pivot_ba`` None, r2 is NaN, p_B = p_A and r2 is left out of Q;
    * Φ (``outside``): the mean distance from the midpoint ½(p_A + p_B) to A_t ∩ B_t
      (0 inside); in frames where they do not intersect, the distance to the nearer
      polygon plus the gap between them;
    * Q = exp(-k (r1 + r2 + Φ)) (eq. 7.24).  The terms are pixel distances, so k (0.1
      per pixel in the thesis, at PAL resolution) depends on resolution: double the
      resolution, halve k.

    The terms average over the frames where both features are usable.  The optional
    arguments pass precomputed per-feature transforms and shapely geometries (see
    :func:`estimate_all_pivots`).
    """
    import shapely

    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if b_transforms is None or b_transforms.mapping != mapping:
        b_transforms = feature_frame_transforms(b, mapping, name=names[1])
    if a_transforms is None or a_transforms.mapping != mapping:
        a_transforms = feature_frame_transforms(a, mapping, name=names[0])
    pivot_ab = np.asarray(pivot_ab, dtype=np.float64)
    a_prime, valid = relative_motion(a, b_transforms, a_transforms.valid)
    F = len(a)
    world = np.full((F, 2), np.nan)
    if not valid.any():
        return QualityTerms(float("nan"), float("nan"), float("nan"), 0.0, world)
    r1 = rotation_residual(a_prime, valid, pivot_ab)

    inv_b = b_transforms.inverse()[valid]
    p_a = np.einsum("fij,j->fi", inv_b[:, :, :2], pivot_ab) + inv_b[:, :, 2]
    if pivot_ba is not None:
        inv_a = a_transforms.inverse()[valid]
        p_b = np.einsum("fij,j->fi", inv_a[:, :, :2], np.asarray(pivot_ba, float)) \
            + inv_a[:, :, 2]
        r2 = float(np.mean(np.linalg.norm(p_a - p_b, axis=1)))
    else:
        p_b, r2 = p_a, float("nan")
    mid = (p_a + p_b) / 2
    world[valid] = mid

    if geoms_a is None:
        geoms_a = polygon_geometries(a, a_transforms.valid)
    if geoms_b is None:
        geoms_b = polygon_geometries(b, b_transforms.valid)
    if intersections is None:
        intersections = pair_intersections(geoms_a, geoms_b)
    inter = intersections[valid]
    points = shapely.points(mid)
    empty = shapely.is_empty(inter)
    dist = np.zeros(len(mid))
    if (~empty).any():
        dist[~empty] = shapely.distance(points[~empty], inter[~empty])
    if empty.any():
        ga, gb = geoms_a[valid][empty], geoms_b[valid][empty]
        dist[empty] = (np.minimum(shapely.distance(points[empty], ga),
                                  shapely.distance(points[empty], gb))
                       + shapely.distance(ga, gb))
    outside = float(np.mean(dist))
    total = r1 + (0.0 if math.isnan(r2) else r2) + outside
    quality = float(math.exp(-k * total)) if math.isfinite(total) else 0.0
    return QualityTerms(r1, r2, outside, quality, world)


# ----------------------------------------------------------------------------- the test


@dataclass(frozen=True)
class ArticulationTest:
    """The articulation test of one ordered pair (:func:`articulation_test`)."""

    #: the static-pivot model's extra cost over free motion, in units of its BIC
    #: penalty: <= 1 when "A turns about a static pivot in B" is the better model
    score: float
    #: F: the extra squared residual per constrained coordinate over the noise variance
    f_statistic: float
    #: RMS distance (px) the joint point wanders in B's frame, per frame
    wander: float
    #: the noise std (px per coordinate) the test is scaled by, from the data
    noise: float
    #: frames the test used
    frames: int


def track_noise(z: np.ndarray) -> float:
    """Noise std per coordinate of point trajectories ``z`` ``(V, n)`` (complex, frames
    consecutive), from their second differences: for white noise of std σ,
    |z_{t+1} - 2 z_t + z_{t-1}|² is exponential with mean 12 σ² (each coordinate's
    variance 6 σ²), so σ² = median / (12 ln 2).  The median keeps fast moves and
    glitches from inflating it; smooth motion adds its acceleration, so the estimate
    errs high (a more lenient test), never low."""
    if len(z) < 3:
        return 0.0
    d = z[2:] - 2 * z[1:-1] + z[:-2]
    return float(np.sqrt(np.median(np.abs(d) ** 2) / (12 * math.log(2))))


def articulation_test(a_prime: np.ndarray, valid: np.ndarray, pivot: np.ndarray,
                      exclude: np.ndarray | None = None) -> ArticulationTest:
    """Does "A turns about a static pivot in B" explain A's motion relative to B?

    A model comparison on A' (A in B's frame, eq. 7.1) over the usable frames
    (``exclude``: frame indices left out, the robust fit's glitches):

    * free motion: A' is a similarity of one shape per frame,
      ``A'_t,i = τ_t + α_t w_i`` (complex α_t: turn and scale, so foreshortening is
      free in both models); its residual is the rank-1 remainder of the row-centred
      vertex matrix;
    * the joint: the same with τ_t = p fixed, ``A'_t,i = p + α_t w_i``: 2 fewer
      parameters per frame, p from the pivot fit; the rank-1 remainder of A' - p.

    The noise variance σ² per coordinate comes from the data: the larger of the free
    model's residual variance (shape noise) and :func:`track_noise` of the joint
    model's residuals over time (frame-to-frame jitter, which a rigid tracker's noise
    is made of: white, where a joint that is not there leaves a smooth drift).
    F = (RSS_joint - RSS_free) / ((2T - 2) σ²) is the extra cost per constrained
    coordinate; the Bayesian information criterion prefers the joint when
    F <= ln N (N = 2nT coordinates), so the score F / ln N is <= 1 for a joint.
    Every term is a ratio of squared pixel quantities and counts, so the decision does
    not depend on the pixel scale.
    """
    use = np.asarray(valid, bool).copy()
    if exclude is not None and len(exclude):
        use[np.asarray(exclude, int)] = False
    z = _as_complex(a_prime[use])
    T, n = z.shape if z.ndim == 2 else (0, 0)
    if T < 3 or n < 2:
        return ArticulationTest(float("nan"), float("nan"), float("nan"), float("nan"), T)
    zc = z - z.mean(axis=1, keepdims=True)
    sv_free = np.linalg.svd(zc, compute_uv=False)
    rss_free = float(np.sum(sv_free[1:] ** 2))
    about = z - complex(pivot[0], pivot[1])                 # A' about the joint
    u, sv_joint, vh = np.linalg.svd(about, full_matrices=False)
    rss_joint = float(np.sum(sv_joint[1:] ** 2))
    extra = max(rss_joint - rss_free, 0.0)
    dof_free = max(2 * n * T - (4 * T + 2 * n - 4), 1)
    # the joint model's residual per frame and vertex: a tracker's jitter makes it
    # change from frame to frame, a joint that is not there makes it drift smoothly
    residual = about - sv_joint[0] * np.outer(u[:, 0], vh[0])
    runs = np.flatnonzero(use)
    consecutive = np.split(np.arange(len(runs)), np.flatnonzero(np.diff(runs) > 1) + 1)
    jitter = [track_noise(residual[c]) for c in consecutive if len(c) >= 3]
    noise2 = max(rss_free / dof_free, float(np.median(jitter)) ** 2 if jitter else 0.0)
    size2 = float(np.mean(np.abs(zc) ** 2))
    noise2 = max(noise2, 1e-18 * size2)          # exact data: a floor, not a division by 0
    f_stat = extra / ((2 * T - 2) * noise2)
    score = f_stat / math.log(2 * n * T)
    return ArticulationTest(float(score), float(f_stat), math.sqrt(extra / (n * T)),
                            math.sqrt(noise2), T)


def near_fraction(geoms_a: np.ndarray, geoms_b: np.ndarray, gap: float) -> tuple[float, int]:
    """Fraction of co-visible frames in which two polygons are within ``gap`` pixels
    (touching or overlapping: distance 0), and the number of co-visible frames."""
    import shapely

    both = np.array([ga is not None and gb is not None for ga, gb in zip(geoms_a, geoms_b)],
                    dtype=bool)
    n = int(both.sum())
    if n == 0:
        return 0.0, 0
    d = shapely.distance(geoms_a[both].astype(object), geoms_b[both].astype(object))
    return float(np.mean(d <= gap)), n


def feature_size(geoms: np.ndarray) -> float:
    """A feature's size: the median over its frames of sqrt(polygon area), pixels."""
    import shapely

    ok = np.array([g is not None for g in geoms], dtype=bool)
    if not ok.any():
        return 0.0
    return float(np.median(np.sqrt(shapely.area(geoms[ok].astype(object)))))


# ----------------------------------------------------------------------------- all pairs


#: pairs are tested when their polygons come within this fraction of the larger
#: part's size (sqrt of its area) of each other: a roto artist draws a head above a
#: torso with the neck between them, a foot below a shin, touching or not
DEFAULT_MAX_GAP = 0.5


def rejection_note(feature: str, about: str, test: ArticulationTest) -> str:
    """The reason a pair fails the articulation test, for the pivots file."""
    return (f"{feature!r} turns about no static pivot of {about!r} (articulation score "
            f"{test.score:.2f} > 1): the joint wanders {test.wander:.2f} px RMS against "
            f"{test.noise:.2f} px of track noise, so free motion explains the pair "
            "better (BIC)")


def disagreeing_directions(estimates: dict, sizes: dict) -> dict:
    """``estimates`` (``{(A, B): PivotEstimate}``) with each pair whose two directions
    put the joint in different places marked unreliable.

    A joint is one point fixed in both parts, so A's pivot about B and B's about A are
    the same point of frame 1 (exactly so for exact motion, under either motion
    model).  Where the relative motion is not a turn about one point the two fits
    answer different questions and can land anywhere: on the jumping-jacks shot the
    head barely turns on the torso, whose polygon follows a shirt that stretches as the
    arms go up, and the similarity model's fixed points were at the hips and 16 px
    above the frame, 288 px apart; their midpoint beside the ear was the neck, and
    exaggerating the head's turn about it tore the collar.  Where one direction turns
    too little to be reliable, its fit can land thousands of px away, and the joint a
    doll is then held together by (RecoverStructure's ``attach``) was their midpoint.
    Two directions farther apart than the smaller part's size (:func:`feature_size`;
    a joint lies near both parts), reliable or not, do not locate the joint: both
    become the placeholder where the parts meet (:func:`_placeholder_pivot`) with
    ``reliable=False`` and a note giving the distance, as for a pair that does not
    turn.  The other pairs are returned as they are."""
    out = dict(estimates)
    for (fa, fb), est in estimates.items():
        rev = estimates.get((fb, fa))
        if rev is None or fa > fb:          # (each unordered pair once)
            continue
        apart = float(np.linalg.norm(np.asarray(est.pivot) - np.asarray(rev.pivot)))
        size = min(sizes.get(fa, 0.0), sizes.get(fb, 0.0))
        if not (size > 0 and apart > size):
            continue
        for (a, b), e in (((fa, fb), est), ((fb, fa), rev)):
            a_ref = frame1_polygon(e.a_prime, e.valid, e.transforms.reference_index)
            note = (f"{a!r} about {b!r} and {b!r} about {a!r} put the pivot {apart:.0f} px "
                    f"apart, more than the smaller part's size ({size:.0f} px): the "
                    "motion does not locate the joint; the pivot is where the parts meet"
                    + (f" ({e.note})" if e.note else ""))
            out[(a, b)] = replace(
                e, pivot=_placeholder_pivot(a_ref, e.transforms.reference),
                reliable=False, note=note)
    return out


def estimate_all_pivots(tracks: Tracks, method: str = DEFAULT_METHOD, interval: int = 25,
                        stride: int = 1, weighting: str = "half_angle",
                        min_overlap: float = 0.5, k: float = 0.1,
                        min_rotation: float = 0.05, refine_frame1: bool = True,
                        max_gap: float = DEFAULT_MAX_GAP, loss: str = "soft_l1",
                        motion: str = "auto", features=None, warn=None, progress=None) -> Pivots:
    """Pivot, quality terms and articulation test for every ordered pair of features
    that are near each other (7.2-7.3).

    A pair is tested when its polygons overlap or come within ``max_gap`` x the
    larger one's size (sqrt of its area) of each other in at least ``min_overlap`` of
    the frames where both are visible (docs/thesis.md item 8 with a gap: roto artists do
    not draw a head overlapping its torso; ``max_gap=0``: touching or overlapping
    only; ``min_overlap=0`` tests every pair seen together).  For each ordered pair
    (A about B) the pivot comes from :func:`estimate_pivot` (with the robust
    ``loss``), r1, r2, Φ, Q from :func:`pivot_quality_terms` (using the reverse
    pair's pivot for r2) and the scale-free ``score`` from :func:`articulation_test`;
    a pair that fails the test (score > 1) says why in its ``note``.  An unreliable
    pivot (no rotation, too few frames) gets quality 0 and its note, whatever its
    terms: the thesis classifies rigidly joined features as not articulated.
    ``features`` optionally restricts the features considered; ``warn(msg)`` receives
    a message per unreliable pair; ``progress(iterable, total=, desc=)`` wraps the
    loop over pairs (e.g. ``ctx.progress``).  Raises :class:`InputDataError` naming
    the feature for a feature with fewer than 3 vertices or collinear in every frame.
    """
    names = list(tracks.features if features is None else features)
    unknown = [n for n in names if n not in tracks.polygons]
    if unknown:
        raise InputDataError(f"unknown feature(s) {', '.join(map(repr, unknown))}")
    mapping = METHOD_MAPPING[method]
    polys = {n: tracks.polygons[n] for n in names}
    usable = {n: check_feature(polys[n], n) for n in names}
    transforms = {n: feature_frame_transforms(polys[n], mapping, n, usable[n]) for n in names}
    geoms = {n: polygon_geometries(polys[n], usable[n]) for n in names}
    sizes = {n: feature_size(geoms[n]) for n in names}

    tested = {}
    for fa, fb in itertools.combinations(names, 2):
        gap = max_gap * max(sizes[fa], sizes[fb])
        frac, together = near_fraction(geoms[fa], geoms[fb], gap)
        if together >= 2 and frac >= min_overlap:
            tested[(fa, fb)] = tested[(fb, fa)] = pair_intersections(geoms[fa], geoms[fb])

    estimates = {}
    ordered = [(fa, fb) for fa, fb in itertools.permutations(names, 2) if (fa, fb) in tested]
    if progress is not None:
        ordered = progress(ordered, total=len(ordered), desc="pivots")
    for fa, fb in ordered:
        estimates[(fa, fb)] = estimate_pivot(
            polys[fa], polys[fb], method, interval, stride, weighting, min_rotation,
            feature=fa, about=fb, b_transforms=transforms[fb], usable_a=usable[fa],
            refine_frame1=refine_frame1, loss=loss, motion=motion)

    estimates = disagreeing_directions(estimates, sizes)
    pairs = []
    for (fa, fb), est in estimates.items():
        rev = estimates.get((fb, fa))
        terms = pivot_quality_terms(
            polys[fa], polys[fb], est.pivot, None if rev is None else rev.pivot, k=k,
            mapping=mapping, a_transforms=transforms[fa], b_transforms=transforms[fb],
            intersections=tested[(fa, fb)], geoms_a=geoms[fa], geoms_b=geoms[fb])
        quality = terms.quality if est.reliable else 0.0
        note = est.note
        score = wander = float("nan")
        if est.reliable:
            test = articulation_test(est.a_prime, est.valid, est.pivot, est.outliers)
            score, wander = test.score, test.wander
            if score > 1:
                note = rejection_note(fa, fb, test)
        elif warn is not None:
            warn(f"pivot of {fa!r} about {fb!r}: {est.note}")
        if len(est.outliers) and not note:
            note = (f"{len(est.outliers)} frame(s) left out of the joint fit as tracker "
                    f"glitches: {', '.join(str(int(tracks.frames[i])) for i in est.outliers)}")
        pairs.append(PivotPair(feature=fa, about=fb, pivot=est.pivot, r1=terms.r1,
                               r2=terms.r2, outside=terms.outside, quality=quality,
                               estimates=est.estimates, weights=est.weights,
                               angles=est.angles, reliable=est.reliable, note=note,
                               score=score, wander=wander, outliers=est.outliers))
    return Pivots(pairs=tuple(pairs), method=method, frames=tracks.frames)


# ----------------------------------------------------------------------------- nodes


class EstimatePivots(Node):
    """Estimate the static pivot of every near ordered feature pair (7.2-7.3).

    For each ordered pair (A about B) whose polygons overlap or come within
    ``max_gap`` of each other in at least ``min_overlap`` of their co-visible frames,
    the pivot of A in B's frame-1 coordinates (a robust joint fit; glitch frames are
    flagged), its per-interval estimates, the quality terms r1, r2, Φ (``outside``)
    and Q = exp(-k (r1 + r2 + Φ)), and the scale-free articulation test ``score``
    (<= 1: a joint; a failing pair's ``note`` says why).  ``k`` is per pixel: it depends on the
    plate's resolution (0.1 suits PAL-sized plates; halve it at double resolution).
    Pairs without rotation, and pairs whose two directions put the pivot farther
    apart than the smaller part's size (:func:`disagreeing_directions`: the motion does
    not locate the joint; their pivot is the placeholder where the parts meet), are
    marked unreliable with quality 0.
    """

    version = 3
    inputs = (Input("tracks", Tracks, "tracked polygons of the subject's parts"),)
    outputs = (Output("pivots", Pivots, "pivot and quality terms per ordered pair"),)
    params = (
        Param("method", "str", DEFAULT_METHOD, "pivot algorithm (joint_least_squares is "
              "ours; the others are the thesis's algorithms 1-4)", choices=METHODS),
        Param("interval", "int", 25, "frames between the samples of an interval (Δ)",
              min=1),
        Param("stride", "int", 1, "frames between interval starts", min=1),
        Param("weighting", "str", "half_angle", "interval confidence weight ω(θ), "
              "eq. 7.11 (literal = |sin 2θ| as printed)", choices=WEIGHTINGS),
        Param("min_overlap", "float", 0.5, "fraction of co-visible frames in which a "
              "pair's polygons must intersect for it to be tested", min=0.0, max=1.0),
        Param("k", "float", 0.1, "quality decay per pixel of r1 + r2 + Φ (eq. 7.24; "
              "resolution dependent)", min=0.0),
        Param("min_rotation", "float", 0.05, "radians of relative rotation below which "
              "a pivot is flagged unreliable", min=0.0),
        Param("refine_frame1", "bool", True, "joint_least_squares/maximum_likelihood: "
              "locate B's frame-1 pose from both features' frame-1 vertices"),
        Param("max_gap", "float", DEFAULT_MAX_GAP, "test pairs whose polygons come "
              "within this fraction of the larger part's size (sqrt area) of each other "
              "(0: touching or overlapping only)", min=0.0),
        Param("loss", "str", "soft_l1", "joint_least_squares/maximum_likelihood: robust "
              "loss of the joint fit over frames (glitch frames are flagged and left "
              "out; linear = plain least squares)", choices=LOSSES),
        Param("motion", "str", "auto", "joint_least_squares/maximum_likelihood: A's "
              "motion about the pivot: rigid, similarity (turn and scale: parts that "
              "foreshorten), or auto (per pair, by BIC)", choices=MOTIONS),
    )

    def compute(self, ctx, tracks):
        try:
            pivots = estimate_all_pivots(tracks, warn=ctx.warn, progress=ctx.progress,
                                         **ctx.params)
        except InputDataError as e:
            raise ctx.error(str(e)) from None
        return {"pivots": pivots}


def plot_pivot_pair(pair: PivotPair, tracks: Tracks, path: str) -> None:
    """Figure 7-4: a pair's per-interval pivots, their weighted mean, the pivot, and
    both polygons at frame 1 (A mapped into B's frame-1 coordinates by eq. 7.1); the
    right panel zooms on the estimates."""
    from .plots import new_figure, save_figure

    a = tracks.polygons[pair.feature]
    b = tracks.polygons[pair.about]
    tr = feature_frame_transforms(b, "affine", pair.about)
    a_prime, valid = relative_motion(a, tr)
    fig, axes = new_figure(1, 2, figsize=(11, 5))
    a_ref = frame1_polygon(a_prime, valid, tr.reference_index)
    mean = weighted_mean_pivot(pair.estimates, pair.weights) if len(pair.estimates) else None
    for ax in axes:
        if np.isfinite(tr.reference).all():
            ax.fill(*tr.reference.T, alpha=0.25, color="tab:blue",
                    label=f"{pair.about} (B)")
        if a_ref is not None:
            ax.fill(*a_ref.T, alpha=0.25, color="tab:orange", label=f"{pair.feature} (A)")
        if len(pair.estimates):
            w = np.nan_to_num(pair.weights / max(np.nanmax(pair.weights, initial=0.0),
                                                 1e-300))
            ax.scatter(*pair.estimates.T, s=4 + 30 * w, c="k", alpha=0.5,
                       label="per-interval estimates (size = weight)")
        if mean is not None:
            ax.plot(*mean, "s", ms=10, mfc="none", mec="tab:green", mew=2,
                    label="weighted mean")
        ax.plot(*pair.pivot, "*", ms=14, color="tab:red", label="pivot")
        ax.set_aspect("equal")
    # zoom: the central 80% of the estimates around the pivot
    if len(pair.estimates):
        d = np.linalg.norm(pair.estimates - pair.pivot, axis=1)
        half = max(float(np.quantile(d, 0.8)) * 1.2, 2.0)
    else:
        half = 10.0
    axes[1].set_xlim(pair.pivot[0] - half, pair.pivot[0] + half)
    axes[1].set_ylim(pair.pivot[1] - half, pair.pivot[1] + half)
    for ax in axes:
        ax.invert_yaxis()                                    # image coordinates, y down
    axes[1].set_title("zoom on the estimates")
    axes[0].set_title(f"pivot of {pair.feature} about {pair.about}: Q = {pair.quality:.3f}"
                      + ("" if pair.reliable else " (unreliable)"))
    axes[0].legend(loc="best", fontsize=8)
    save_figure(fig, path)


class PlotPivots(Node):
    """Plot one pair's pivot estimates over its polygons at frame 1 (Figure 7-4)."""

    version = 2
    inputs = (Input("pivots", Pivots, "pivot estimates"),
              Input("tracks", Tracks, "the tracks the pivots were estimated from"))
    outputs = ()
    params = (
        Param("path", "path", None, "output image (.png or .svg)", required=True,
              validate=plot_path),
        Param("feature", "str", None, "feature A of the pair (default: that of the best "
              "pair about 'about', or of the best pair)", nullable=True),
        Param("about", "str", None, "feature B of the pair (default: that of the best "
              "pair of 'feature', or of the best pair)", nullable=True),
    )

    def compute(self, ctx, pivots, tracks):
        p = ctx.params
        feature, about = p.get("feature"), p.get("about")
        pairs = [q for q in pivots.pairs if (not feature or q.feature == feature)
                 and (not about or q.about == about)]
        if not pairs:
            if feature or about:
                raise ctx.error(f"no pivot estimated for {feature or 'any feature'!r} "
                                f"about {about or 'any feature'!r}")
            raise ctx.error("no pivot pairs to plot")
        # the named pair, or the best of those that match what is named
        pair = max(pairs, key=lambda q: q.quality)
        for name in (pair.feature, pair.about):
            if name not in tracks.polygons:
                raise ctx.error(f"feature {name!r} is not in the tracks")
        try:
            plot_pivot_pair(pair, tracks, p["path"])
        except NodegraphError as e:
            raise ctx.error(str(e)) from None
        return {}
