"""Pose vectors and forward kinematics (thesis 7.3, eq. 7.25; docs/thesis.md items 11-13).

The pose vector of one tree is ``[phi, r, theta, s]`` of the root's LCAT from frame 1
(translation in polar form), then one relative angle per non-root feature in pre-order
(children visited by name).  The root's transform acts about its reference centroid
``c``::

    x' = s R(theta) (x - c) + c + t,      t = r (cos phi, sin phi)

A child's transform is its parent's transform composed with a rotation by its relative
angle about the parent-child pivot (frame-1 coordinates); children inherit the root's
scale.  Labels: ``<root>.phi``, ``<root>.r``, ``<root>.theta``, ``<root>.s``, then
``<feature>.theta`` per non-root feature; trees follow one another in skeleton order.

The fit (:func:`fit_poses`, node ``FitPose``) starts each frame from the thesis's
initial estimate, the per-feature LCATs from frame 1 (:func:`similarity_fit`), or from
the previous frame's pose if that fits better, then minimises the squared distances of
the visible vertices by ``least_squares`` (Levenberg-Marquardt with the analytic
Jacobian of :class:`TreeModel`) or ``nelder_mead`` (the thesis's).  :func:`poses_to_tracks`
(node ``PoseToTracks``) is :func:`forward_kinematics`, its exact inverse on clean data.
:func:`refined_fit_residual` scores a candidate structure for RecoverStructure.
"""

from __future__ import annotations

import copy

import numpy as np

from ..errors import InputDataError
from ..graph.types import Poses, Skeleton, Tracks, Tree
from .affine import affine_points, matmul2, matvec2


def unwrap_finite(angles: np.ndarray) -> np.ndarray:
    """``np.unwrap`` over the finite entries of a 1-D signal; a NaN stays NaN there only
    (``np.unwrap`` itself would turn every later entry NaN)."""
    out = np.array(angles, dtype=np.float64)
    ok = np.isfinite(out)
    out[ok] = np.unwrap(out[ok])
    return out


def is_angle_label(label: str) -> bool:
    """A pose component in radians: ``<root>.phi``, ``<root>.theta``, ``<feature>.theta``."""
    return label.endswith((".theta", ".phi"))


def unwrap_pose_angles(values: np.ndarray, labels) -> np.ndarray:
    """``values`` with every angle column unwrapped over time (DESIGN.md "Conventions":
    angles are unwrapped before any filter).  Poses from FitPose already are; poses
    read from a file or overridden by hand may jump by 2 pi, which a filter would
    smear.  A 2 pi shift changes no polygon, so forward kinematics is unaffected."""
    out = np.array(values, dtype=np.float64, copy=True)
    for i, lab in enumerate(labels):
        if is_angle_label(lab):
            out[:, i] = unwrap_finite(out[:, i])
    return out


def pose_labels(skeleton: Skeleton) -> list[str]:
    """Column labels of the pose vector of ``skeleton`` (eq. 7.25), all trees: the
    rule lives with the type, :meth:`Skeleton.pose_labels`."""
    return skeleton.pose_labels()


def reference_centroid(reference: np.ndarray) -> np.ndarray:
    """Centroid of a reference polygon: the mean of its vertices (the LCAT's centre)."""
    return np.nanmean(np.asarray(reference, dtype=np.float64), axis=0)


def _rot(theta: np.ndarray) -> np.ndarray:
    """(..., 2, 2) rotation matrices."""
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def tree_transforms(skeleton: Skeleton, tree: Tree, values: np.ndarray,
                    labels: list[str] | tuple[str, ...]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per-feature affine transforms of one tree from frame-1 to each pose.

    ``values`` is ``(frames, dims)`` with columns named by ``labels``.  Returns
    ``{feature: (A, b)}`` with ``A`` of shape ``(frames, 2, 2)`` and ``b`` of shape
    ``(frames, 2)`` such that a frame-1 point ``x`` maps to ``A @ x + b``
    (docs/thesis.md item 12).
    """
    values = np.atleast_2d(np.asarray(values, dtype=np.float64))
    col = {lab: i for i, lab in enumerate(labels)}
    root = tree.root
    phi = values[:, col[f"{root}.phi"]]
    r = values[:, col[f"{root}.r"]]
    theta = values[:, col[f"{root}.theta"]]
    s = values[:, col[f"{root}.s"]]
    c = reference_centroid(skeleton.features[root].reference)
    t = np.stack([r * np.cos(phi), r * np.sin(phi)], -1)
    A_root = s[:, None, None] * _rot(theta)
    # fixed-order 2x2 products, not BLAS: Retexture re-derives these in every farm
    # worker, and its pixels must not depend on the machine (nodegraph.nodes.affine)
    b_root = c + t - matvec2(A_root, c)
    out = {root: (A_root, b_root)}
    joints = {j.child: j for j in tree.joints}
    for feat in skeleton.preorder(tree)[1:]:
        j = joints[feat]
        A_p, b_p = out[j.parent]
        R = _rot(values[:, col[f"{feat}.theta"]])
        p = j.pivot
        # x -> A_p (p + R (x - p)) + b_p
        A = matmul2(A_p, R)
        b = matvec2(A_p, p - matvec2(R, p)) + b_p
        out[feat] = (A, b)
    return out


def forward_kinematics(skeleton: Skeleton, values: np.ndarray,
                       labels: list[str] | tuple[str, ...]) -> dict[str, np.ndarray]:
    """Polygons of every feature at each pose: ``{feature: (frames, vertices, 2)}``.

    The forward map of docs/thesis.md item 12, the exact inverse of the pose fit on
    noise-free data.
    """
    out: dict[str, np.ndarray] = {}
    for tree in skeleton.trees:
        for feat, (A, b) in tree_transforms(skeleton, tree, values, labels).items():
            ref = skeleton.features[feat].reference
            out[feat] = affine_points(A, b, ref)
    return out


# ============================================================================ pose fit
#
# Everything below fits the pose vector of eq. 7.25 to tracked polygons (FitPose) and
# turns poses back into polygons (PoseToTracks).  The fit works, per tree and per
# frame, on an internal vector ``q = [tx, ty, theta, s, theta_1 .. theta_n]`` with the
# root's translation in Cartesian form: the polar form of eq. 7.25 is singular at
# r = 0 (phi undefined, d/dphi = 0), which would stall any optimiser on a subject at
# rest; (phi, r) are read off t only when the Poses are assembled (docs/thesis.md item 11).

FIT_METHODS = ("least_squares", "nelder_mead")

#: weight of the prior that pulls each parameter towards the previous frame, in pixels
#: of vertex motion per unit of (pixel-scaled) parameter.  It only decides directions
#: the data leave free (a hidden feature's angle, a root seen only through one child);
#: elsewhere it shifts the solution by ~PRIOR_WEIGHT**2 x (frame-to-frame motion), ~1e-12 px.
PRIOR_WEIGHT = 1e-6


def similarity_fit(src: np.ndarray, dst: np.ndarray, mask: np.ndarray | None = None):
    """Least-squares similarity transforms (LCATs) mapping ``src`` onto ``dst``.

    ``src`` is ``(V, 2)`` or ``(F, V, 2)``, ``dst`` is ``(F, V, 2)``; ``mask``
    ``(F, V)`` marks the vertex pairs to use (default: where both are finite).  Points
    are treated as complex numbers, so the map ``z -> a z + d`` (``a = s e^{i theta}``)
    minimising ``sum |a src + d - dst|^2`` is closed-form.  Returns ``(s, theta, d)``
    of shapes ``(F,)``, ``(F,)``, ``(F, 2)``; NaN where fewer than two vertices are
    usable.  This is the thesis's per-feature LCAT from frame 1 (initial pose, 7.3).
    """
    dst = np.asarray(dst, dtype=np.float64)
    src = np.broadcast_to(np.asarray(src, dtype=np.float64), dst.shape)
    ok = np.isfinite(src).all(-1) & np.isfinite(dst).all(-1)
    if mask is not None:
        ok &= np.asarray(mask, bool)
    w = ok.astype(np.float64)
    zs = np.where(ok, src[..., 0] + 1j * src[..., 1], 0)
    zd = np.where(ok, dst[..., 0] + 1j * dst[..., 1], 0)
    n = w.sum(-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        ms = zs.sum(-1) / n
        md = zd.sum(-1) / n
        cs = np.where(ok, zs - ms[:, None], 0)
        cd = np.where(ok, zd - md[:, None], 0)
        a = (cd * np.conj(cs)).sum(-1) / (np.abs(cs) ** 2).sum(-1)
        d = md - a * ms
    bad = n < 2
    a = np.where(bad, np.nan, a)
    d = np.where(bad, np.nan, d)
    return np.abs(a), np.angle(a), np.stack([d.real, d.imag], -1)


def apply_similarity(s, theta, d, points: np.ndarray) -> np.ndarray:
    """Apply ``x -> s R(theta) x + d`` (one transform, or one per frame) to points."""
    return np.einsum("...ij,...vj->...vi", np.asarray(s)[..., None, None] * _rot(theta),
                     points) + np.asarray(d)[..., None, :]


def wrap_near(angle, reference):
    """``angle`` plus the multiple of 2 pi that brings it nearest ``reference``."""
    return angle - 2 * np.pi * np.round((angle - reference) / (2 * np.pi))


class TreeModel:
    """The articulated model of one tree, set up for fast residuals and Jacobians.

    World position of a vertex ``x`` of feature ``i`` (docs/thesis.md item 12, unrolled)::

        y = W_i + s R(Theta_i) (x - P_i),    Theta_i = theta_0 + sum of theta_j on the
                                             path from the root to i,
        W_i = W_parent + s R(Theta_parent) (P_i - P_parent),   W_root = c + t,

    with ``P_i`` the parent-child pivot (frame 1) and ``P_root = c`` the root's
    reference centroid.  Hence ``dy/dtheta_j = Jrot (y - W_j)`` for every ``j`` on the
    vertex's path (rotating about ``W_j`` moves everything below it), ``dy/dt = I`` and
    ``dy/ds = (y - W_root) / s``: the analytic Jacobian of the least-squares fit.
    """

    def __init__(self, skeleton: Skeleton, tree: Tree):
        self.tree = tree
        self.order = skeleton.preorder(tree)
        n = len(self.order)
        index = {f: i for i, f in enumerate(self.order)}
        joints = {j.child: j for j in tree.joints}
        self.parent = np.zeros(n, dtype=np.int64)
        self.pivot = np.zeros((n, 2))
        self.centroid = reference_centroid(skeleton.features[tree.root].reference)
        self.pivot[0] = self.centroid
        for f in self.order[1:]:
            self.parent[index[f]] = index[joints[f].parent]
            self.pivot[index[f]] = joints[f].pivot
        # ancestor-or-self matrix: anc[i, j] = 1 when j is on the path root -> i
        self.anc = np.zeros((n, n))
        for i in range(n):
            k = i
            self.anc[i, k] = 1
            while k != 0:
                k = self.parent[k]
                self.anc[i, k] = 1
        refs = [np.asarray(skeleton.features[f].reference, dtype=np.float64)
                for f in self.order]
        self.n_vertices = [len(r) for r in refs]
        self.reference = np.concatenate(refs, axis=0)               # (V, 2)
        self.feature_of_vertex = np.repeat(np.arange(n), self.n_vertices)
        self.offsets = np.concatenate([[0], np.cumsum(self.n_vertices)])
        self._derive_geometry()
        self.n_params = 4 + n - 1
        # size of the tree (rms vertex radius about the root centroid), to put angles
        # and scale on a pixel scale for the prior and the Nelder-Mead simplex
        self.size = float(np.sqrt(np.mean(np.sum((self.reference - self.centroid) ** 2, -1))))
        self.size = max(self.size, 1.0)
        self.param_scale = np.array([1.0, 1.0, self.size, self.size] + [self.size] * (n - 1))

    def _derive_geometry(self) -> None:
        # edge vectors P_i - P_parent, rotated by Theta_parent to chain the pivots
        self.edge = self.pivot - self.pivot[self.parent]
        self.edge[0] = 0.0
        self.local = self.reference - self.pivot[self.feature_of_vertex]

    def with_geometry(self, reference: np.ndarray, pivots: np.ndarray) -> "TreeModel":
        """A copy with new reference vertices ``(V, 2)`` and joint pivots ``(n - 1, 2)``
        (the root's centroid, size and parameter scales are kept)."""
        m = copy.copy(self)
        m.reference = reference
        m.pivot = self.pivot.copy()
        m.pivot[1:] = pivots
        m._derive_geometry()
        return m

    # -- evaluation ---------------------------------------------------------------
    def angles(self, q: np.ndarray) -> np.ndarray:
        """Relative angles per feature: the root's theta, then each theta_i."""
        return np.concatenate([[q[2]], q[4:]])

    def world(self, q: np.ndarray):
        """World vertex positions ``(V, 2)``, absolute angles and world pivots."""
        t, s = q[0:2], q[3]
        Theta = self.anc @ self.angles(q)                        # (n,) absolute angles
        c, sn = np.cos(Theta), np.sin(Theta)
        ep = self.edge
        cp, sp = c[self.parent], sn[self.parent]
        u = np.stack([cp * ep[:, 0] - sp * ep[:, 1], sp * ep[:, 0] + cp * ep[:, 1]], -1)
        W = self.centroid + t + s * (self.anc @ u)               # (n, 2) world pivots
        f = self.feature_of_vertex
        lx, ly = self.local[:, 0], self.local[:, 1]
        cf, sf = c[f], sn[f]
        y = W[f] + s * np.stack([cf * lx - sf * ly, sf * lx + cf * ly], -1)
        return y, Theta, W

    def jacobian(self, q: np.ndarray, y: np.ndarray, W: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Jacobian ``(2 * len(rows), n_params)`` of the vertex positions ``y[rows]``."""
        f = self.feature_of_vertex[rows]
        yr = y[rows]
        m = len(rows)
        J = np.zeros((m, 2, self.n_params))
        J[:, 0, 0] = 1.0
        J[:, 1, 1] = 1.0
        d0 = yr - W[0]
        J[:, 0, 3] = d0[:, 0] / q[3]
        J[:, 1, 3] = d0[:, 1] / q[3]
        # rotation about W_j: Jrot (y - W_j) = (-(y - W_j)_y, (y - W_j)_x), on the path
        diff = yr[:, None, :] - W[None, :, :]                    # (m, n, 2)
        on_path = self.anc[f]                                    # (m, n)
        rot_cols = np.stack([-diff[..., 1], diff[..., 0]], 1) * on_path[:, None, :]
        J[:, :, 2] = rot_cols[:, :, 0]
        J[:, :, 4:] = rot_cols[:, :, 1:]
        return J.reshape(2 * m, self.n_params)

    def world_batch(self, Q: np.ndarray):
        """:meth:`world` for many poses at once: ``Q`` is ``(T, n_params)``; returns
        ``y (T, V, 2)``, ``Theta (T, n)`` and ``W (T, n, 2)``."""
        t, s = Q[:, 0:2], Q[:, 3]
        Theta = np.concatenate([Q[:, 2:3], Q[:, 4:]], 1) @ self.anc.T
        c, sn = np.cos(Theta), np.sin(Theta)
        ep = self.edge
        cp, sp = c[:, self.parent], sn[:, self.parent]
        u = np.stack([cp * ep[:, 0] - sp * ep[:, 1], sp * ep[:, 0] + cp * ep[:, 1]], -1)
        W = self.centroid + t[:, None, :] + s[:, None, None] * np.einsum("ij,tjk->tik", self.anc, u)
        f = self.feature_of_vertex
        lx, ly = self.local[:, 0], self.local[:, 1]
        cf, sf = c[:, f], sn[:, f]
        y = W[:, f] + s[:, None, None] * np.stack([cf * lx - sf * ly, sf * lx + cf * ly], -1)
        return y, Theta, W

    def jacobian_batch(self, Q: np.ndarray, y: np.ndarray, W: np.ndarray) -> np.ndarray:
        """:meth:`jacobian` of every vertex for many poses: ``(T, 2V, n_params)``."""
        T, V = y.shape[0], y.shape[1]
        J = np.zeros((T, V, 2, self.n_params))
        J[:, :, 0, 0] = 1.0
        J[:, :, 1, 1] = 1.0
        d0 = (y - W[:, :1]) / Q[:, 3][:, None, None]
        J[:, :, :, 3] = d0
        diff = y[:, :, None, :] - W[:, None, :, :]                  # (T, V, n, 2)
        on_path = self.anc[self.feature_of_vertex]                   # (V, n)
        rot = np.stack([-diff[..., 1], diff[..., 0]], 2) * on_path[None, :, None, :]
        J[:, :, :, 2] = rot[:, :, :, 0]
        J[:, :, :, 4:] = rot[:, :, :, 1:]
        return J.reshape(T, 2 * V, self.n_params)

    def gather_all(self, tracks_polys: dict[str, np.ndarray]) -> np.ndarray:
        """Observed vertices of the tree in every frame, ``(F, V, 2)``."""
        return np.concatenate([tracks_polys[f] for f in self.order], axis=1)


def _initial_estimates(model: TreeModel, polys: dict[str, np.ndarray]):
    """Per-frame LCATs of every feature of the tree from its reference (7.3).

    Returns ``(s, alpha, d)`` arrays of shape ``(F, n)``, ``(F, n)``, ``(F, n, 2)``:
    the scale, absolute angle and offset of ``x -> s R(alpha) x + d`` mapping each
    reference onto its polygon in each frame, NaN where the feature has < 2 vertices.
    """
    out_s, out_a, out_d = [], [], []
    for i, f in enumerate(model.order):
        ref = model.reference[model.offsets[i]:model.offsets[i + 1]]
        s, a, d = similarity_fit(ref, polys[f])
        out_s.append(s)
        out_a.append(a)
        out_d.append(d)
    return np.stack(out_s, 1), np.stack(out_a, 1), np.stack(out_d, 1)


def _lcat_start(model: TreeModel, prev_q: np.ndarray | None, s, alpha, d) -> np.ndarray | None:
    """The thesis's initial pose from one frame's LCATs: the root's LCAT, and each
    child's angle relative to its parent; hidden features borrow the previous frame's
    relative angle.  Angles are wrapped to the branch nearest the previous frame."""
    n = len(model.order)
    if prev_q is None and not np.isfinite(alpha[0]):
        return None
    prev = prev_q if prev_q is not None else np.concatenate([[0, 0, 0, 1], np.zeros(n - 1)])
    q = prev.copy()
    Theta = np.empty(n)
    if np.isfinite(alpha[0]):
        Theta[0] = wrap_near(alpha[0], prev[2])
        sc = s[0]
        # x' = sR x + d  ==  sR (x - c) + c + t   =>   t = d + sR c - c
        c = model.centroid
        R = _rot(Theta[0])
        q[0:2] = d[0] + sc * (R @ c) - c
        q[2] = Theta[0]
        q[3] = sc
    else:
        Theta[0] = prev[2]
    for i in range(1, n):
        p = model.parent[i]
        prev_rel = prev[3 + i]
        if np.isfinite(alpha[i]):
            rel = wrap_near(alpha[i] - Theta[p], prev_rel)
        else:
            rel = prev_rel
        q[3 + i] = rel
        Theta[i] = Theta[p] + rel
    return q


def _observed_params(model: TreeModel, visible_vertex: np.ndarray) -> np.ndarray:
    """Which parameters the visible vertices constrain: the root's four if anything
    is seen; a feature's angle if it or one of its descendants is seen."""
    n = len(model.order)
    seen_feature = np.zeros(n, bool)
    np.logical_or.at(seen_feature, model.feature_of_vertex[visible_vertex], True)
    # feature j is constrained if some seen feature i has j on its path
    constrained = (model.anc[seen_feature].sum(0) > 0) if seen_feature.any() else np.zeros(n, bool)
    obs = np.zeros(model.n_params, bool)
    obs[0:4] = seen_feature.any()
    obs[4:] = constrained[1:]
    return obs


def _fit_frame_least_squares(model: TreeModel, obs: np.ndarray, rows: np.ndarray,
                             q0: np.ndarray, prior: np.ndarray,
                             row_weight: np.ndarray | None = None) -> np.ndarray:
    """scipy.optimize.least_squares (Levenberg-Marquardt, analytic Jacobian) on the
    vertex residuals of the visible vertices plus the weak prior (docs/thesis.md item 13).
    ``row_weight`` (one per row of ``rows``) weights each vertex's squared residual
    (the robust pass of :func:`fit_tree_poses`)."""
    from scipy.optimize import least_squares
    target = obs[rows].ravel()
    w = PRIOR_WEIGHT * model.param_scale
    sw = 1.0 if row_weight is None else np.repeat(np.sqrt(row_weight), 2)

    def residuals(q):
        y, _, _ = model.world(q)
        return np.concatenate([sw * (y[rows].ravel() - target), w * (q - prior)])

    def jac(q):
        y, _, W = model.world(q)
        J = model.jacobian(q, y, W, rows)
        if row_weight is not None:
            J = J * sw[:, None]
        return np.vstack([J, np.diag(w)])

    res = least_squares(residuals, q0, jac=jac, method="lm", xtol=1e-12, ftol=1e-12,
                        gtol=1e-12, max_nfev=200)
    return res.x


def _fit_frame_nelder_mead(model: TreeModel, obs: np.ndarray, rows: np.ndarray,
                           q0: np.ndarray, prior: np.ndarray,
                           row_weight: np.ndarray | None = None) -> np.ndarray:
    """The thesis's fit: Nelder-Mead (scipy.optimize.minimize) on the sum of squared
    vertex distances (weighted by ``row_weight`` if given), from the initial estimate.
    It searches in pixel-scaled coordinates (angles and scale times the tree's size)
    so the simplex is round."""
    from scipy.optimize import minimize
    target = obs[rows]
    w = PRIOR_WEIGHT * model.param_scale
    scale = model.param_scale
    vw = np.ones(len(rows)) if row_weight is None else np.asarray(row_weight, np.float64)

    def cost(z):
        q = q0 + z / scale
        y, _, _ = model.world(q)
        return float(np.sum(vw * np.sum((y[rows] - target) ** 2, -1))
                     + np.sum((w * (q - prior)) ** 2))

    dim = model.n_params
    simplex = np.vstack([np.zeros(dim), np.eye(dim)])        # 1 px steps
    res = minimize(cost, np.zeros(dim), method="Nelder-Mead",
                   options=dict(initial_simplex=simplex, xatol=1e-7, fatol=1e-12,
                                maxiter=400 * dim, maxfev=400 * dim, adaptive=True))
    return q0 + res.x / scale


#: the per-frame fit of each of :data:`FIT_METHODS`
FRAME_FITS = {"least_squares": _fit_frame_least_squares, "nelder_mead": _fit_frame_nelder_mead}


def _fill_unobserved(values: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Linear interpolation over time of each column where it was not observed;
    the nearest observed value before the first / after the last observation."""
    out = values.copy()
    idx = np.arange(len(values))
    for k in range(values.shape[1]):
        ok = known[:, k]
        if ok.all() or not ok.any():
            continue
        out[~ok, k] = np.interp(idx[~ok], idx[ok], values[ok, k])
    return out


# ------------------------------------------------------------------ hidden components
#
# A feature hidden for a while leaves its angle unobserved while the rest of the body
# is seen.  Linear interpolation over time ignores what the seen parts say about the
# hidden one (a swinging arm moves with the legs); a low-rank model of the pose matrix
# uses it: the poses of a coordinated motion lie near a few principal modes, so the
# modes fitted to the visible components of a frame predict its hidden ones.

#: largest rank tried by :func:`fill_hidden_components`
MAX_FILL_RANK = 8
#: iterations and tolerance (in pixel-scaled units) of the SVD imputation
FILL_ITERATIONS = 200
FILL_TOLERANCE = 1e-6


def low_rank_complete(values: np.ndarray, known: np.ndarray, rank: int,
                      iterations: int = FILL_ITERATIONS,
                      tol: float = FILL_TOLERANCE) -> np.ndarray:
    """Iterative SVD imputation (Troyanskaya et al. 2001, "SVDimpute"; the hard-rank
    form of Mazumder et al. 2010's soft-impute) of a matrix ``values`` ``(F, D)``
    whose entries are trusted where ``known``.

    Start from the linear fill over time, then repeat: centre the columns, keep the
    best rank-``rank`` approximation (truncated SVD: the principal modes), and replace
    the unknown entries by it.  Known entries are never changed.  Each step lowers the
    squared distance of the known entries to the rank-``rank`` affine subspace (it is
    an EM / alternating projection), so it converges; it stops when no unknown entry
    moves by more than ``tol``.  Columns must already be on comparable scales.
    """
    X = _fill_unobserved(np.where(known, values, 0.0), known)
    miss = ~known
    if not miss.any() or rank < 1:
        return X
    for _ in range(iterations):
        mean = X.mean(0)
        U, S, Vt = np.linalg.svd(X - mean, full_matrices=False)
        L = (U[:, :rank] * S[:rank]) @ Vt[:rank] + mean
        step = np.max(np.abs(L[miss] - X[miss]))
        X[miss] = L[miss]
        if step < tol:
            break
    return X


def _gap_pattern_shifts(missing: np.ndarray, known: np.ndarray, count: int = 4):
    """Validation masks for :func:`fill_hidden_components`: the real pattern of hidden
    entries moved in time (whole runs, so a 20-frame gap stays a 20-frame gap) to
    where the answer is known.  Shifts alternate forwards and backwards by multiples
    of twice the longest run of frames with hidden entries (so known frames separate
    a moved gap from the real one); a shift is used when most of the moved gap lands
    on known entries.  Returns up to ``count`` boolean masks of known entries to hide."""
    rows = missing.any(1)
    if not rows.any():
        return []
    F = len(missing)
    edges = np.diff(np.r_[0, rows.astype(np.int8), 0])
    longest = int(np.max(np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)))
    step = 2 * longest
    masks = []
    for k in range(1, F // step + 1):
        for s in (k * step, -k * step):
            shifted = np.zeros_like(missing)
            if s > 0:
                shifted[s:] = missing[:F - s]
            else:
                shifted[:F + s] = missing[-s:]
            hide = shifted & known
            if hide.any() and hide.sum() >= 0.5 * missing.sum():
                masks.append(hide)
            if len(masks) == count:
                return masks
    return masks


def fill_hidden_components(values: np.ndarray, known: np.ndarray,
                           scale: np.ndarray) -> tuple[np.ndarray, dict]:
    """Fill the entries of a pose matrix ``values`` ``(F, D)`` not ``known``.

    Frames in which nothing is known have nothing to condition on: they are
    interpolated linearly over time (carried at the ends).  In the other frames the
    hidden components are completed from the pose space's principal modes fitted to
    the visible ones (:func:`low_rank_complete` on the columns times ``scale``, so that
    angles count in pixels of motion).  The rank, or plain linear interpolation when
    the motion has no low-rank structure to use, is chosen by validation on the data
    themselves: the same pattern of gaps moved in time to where the components are
    known (:func:`_gap_pattern_shifts`), each candidate scored by its RMS error there.
    Returns the filled matrix and ``{"method": "linear" | "low_rank", "rank": k,
    "validation_rms": {candidate: error}}``.
    """
    values = np.asarray(values, np.float64)
    known = np.asarray(known, bool)
    info: dict = {"method": "linear", "rank": 0, "validation_rms": {}}
    seen_rows = known.any(1)
    partial = seen_rows & ~known.all(1)
    if not partial.any() or seen_rows.sum() < 3:
        return _fill_unobserved(values, known), info
    scale = np.asarray(scale, np.float64)
    Xs = np.where(known, values, 0.0)[seen_rows] * scale
    K = known[seen_rows]
    missing = ~K
    D = Xs.shape[1]
    ranks = list(range(1, min(MAX_FILL_RANK, D - 1, int(seen_rows.sum()) - 1) + 1))
    masks = _gap_pattern_shifts(missing, K)
    best, best_err = 0, np.inf
    if masks and ranks:
        errs = {0: [], **{k: [] for k in ranks}}
        for hide in masks:
            k_known = K & ~hide
            truth = Xs[hide]
            lin = _fill_unobserved(np.where(k_known, Xs, 0.0), k_known)
            errs[0].append(np.mean((lin[hide] - truth) ** 2))
            for k in ranks:
                errs[k].append(np.mean((low_rank_complete(Xs, k_known, k)[hide] - truth) ** 2))
        rms = {k: float(np.sqrt(np.mean(e))) for k, e in errs.items()}
        info["validation_rms"] = {("linear" if k == 0 else f"rank {k}"): v
                                  for k, v in rms.items()}
        best = min(rms, key=lambda k: (rms[k], k))
        best_err = rms[best]
    out = _fill_unobserved(values, known)
    if best > 0 and np.isfinite(best_err):
        filled = low_rank_complete(Xs, K, best) / scale
        sub = out[seen_rows]
        sub[missing] = filled[missing]
        out[seen_rows] = sub
        # frames with nothing seen: linear between the completed neighbours
        out = _fill_unobserved(out, np.repeat(seen_rows[:, None], D, 1))
        info.update(method="low_rank", rank=int(best))
    return out, info


# ------------------------------------------------------------------ tracker glitches
#
# A tracker that jumps puts one feature tens of pixels off for a frame or two.  Plain
# least squares spreads that error over the whole pose.  The robust pass measures
# each feature's residual in each frame against the noise scale of the whole
# sequence, and refits the frames where some feature is far out with that feature
# down-weighted (a redescending M-estimator by iteratively reweighted least squares):
# a grossly-off feature-frame ends with zero weight, so the other features determine
# the pose and its own angle is filled like a hidden one.

#: default for FitPose's ``outlier_threshold``: a feature's RMS residual, in noise
#: scales, beyond which the frame's feature gets zero weight (down-weighting starts at
#: half of it)
OUTLIER_THRESHOLD = 6.0
#: floor of the noise scale (px): on noise-free tracks the fit's residuals are ~1e-9 px
#: and a scale of that size would call the optimiser's tolerance an outlier
MIN_NOISE_SCALE = 1e-3


def feature_residuals(model: TreeModel, obs: np.ndarray, Q: np.ndarray):
    """Residuals of the poses ``Q`` ``(F, n_params)`` against the observed vertices
    ``obs`` ``(F, V, 2)``.  Returns ``(rms, coords)``: ``rms`` ``(F, n)``, each
    feature's RMS residual per coordinate in each frame (sqrt of the mean over its
    visible vertices of |r|^2 / 2, so that it is about the noise's standard deviation
    on clean tracks; NaN where the feature or the pose is missing), and ``coords``,
    every finite residual coordinate (for the noise scale)."""
    F, n = len(Q), len(model.order)
    rms = np.full((F, n), np.nan)
    ok = np.isfinite(Q).all(1)
    if not ok.any():
        return rms, np.zeros(0)
    y, _, _ = model.world_batch(Q[ok])
    r = y - obs[ok]
    total, cnt = _feature_sums(model, np.sum(r ** 2, -1))          # NaN hidden
    with np.errstate(invalid="ignore", divide="ignore"):
        rms[ok] = np.where(cnt > 0, np.sqrt(total / (2 * cnt)), np.nan)
    return rms, r[np.isfinite(r)]


def _feature_sums(model: TreeModel, sq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per frame and feature, the sum of ``sq`` ``(T, V)`` over the feature's vertices
    and how many of them are finite (NaN ones left out): two ``(T, n)`` arrays."""
    n = len(model.order)
    total = np.empty((len(sq), n))
    cnt = np.empty((len(sq), n), np.int64)
    for i in range(n):
        seg = sq[:, model.offsets[i]:model.offsets[i + 1]]
        cnt[:, i] = np.isfinite(seg).sum(1)
        total[:, i] = np.nansum(seg, 1)
    return total, cnt


def robust_noise_scale(coords: np.ndarray) -> float:
    """The noise scale of the residual coordinates: 1.4826 x their median absolute
    value (the MAD about zero, a consistent estimate of a Gaussian's sigma that 50%
    of outliers cannot move), at least :data:`MIN_NOISE_SCALE`."""
    coords = np.asarray(coords, np.float64)
    if coords.size == 0:
        return MIN_NOISE_SCALE
    return max(1.4826 * float(np.median(np.abs(coords))), MIN_NOISE_SCALE)


def outlier_weights(z: np.ndarray, threshold: float) -> np.ndarray:
    """Weights of feature-frames whose RMS residual is ``z`` noise scales.

    1 up to ``threshold / 2`` (plain least squares there: on Gaussian noise the RMS of
    a feature's >= 4 residual coordinates passes 3 sigma with probability < 1e-6, so
    clean tracks are fitted exactly as before), then Tukey's biweight taper
    ``(1 - u^2)^2`` with ``u`` going 0 -> 1 between ``threshold / 2`` and
    ``threshold``, 0 beyond (a redescending M-estimator: a gross error has no
    influence at all).  NaN (unseen) gives 0."""
    z = np.asarray(z, np.float64)
    half = 0.5 * threshold
    u = np.clip((np.nan_to_num(z, nan=np.inf) - half) / half, 0.0, 1.0)
    return (1.0 - u ** 2) ** 2


def track_jumps(model: TreeModel, obs: np.ndarray) -> np.ndarray:
    """How far each feature's tracked vertices are, in each frame, from the mean of
    the same vertices one frame before and after (px, RMS over the vertices seen in
    all three frames): ``(F, n)``, 0 at the ends and where nothing is comparable.  A
    one-frame tracker jump stands out; smooth motion gives about its acceleration."""
    F, n = obs.shape[0], len(model.order)
    out = np.zeros((F, n))
    if F < 3:
        return out
    d = obs[1:-1] - 0.5 * (obs[:-2] + obs[2:])                      # (F-2, V, 2)
    total, cnt = _feature_sums(model, np.sum(d ** 2, -1))
    out[1:-1] = np.where(cnt > 0, np.sqrt(total / np.maximum(cnt, 1)), 0.0)
    return out


def _robust_refit(model: TreeModel, obs: np.ndarray, Q: np.ndarray, known: np.ndarray,
                  threshold: float, method: str):
    """The robust pass of :func:`fit_tree_poses` over the first pass's poses ``Q``.

    In each frame where some feature's residual passes ``threshold / 2`` noise scales,
    iteratively reweighted least squares with one new suspect at a time: the worst
    feature not yet down-weighted takes its :func:`outlier_weights` weight, the frame
    is refitted, and every down-weighted feature's weight is re-read from its new
    residual (a neighbour the glitch had dragged away comes back to weight 1).  One
    at a time, because the first pass spreads a glitch over the features beside it:
    rejecting every feature it dragged would leave their angles unconstrained.

    Which of the features a glitch dragged is the culprit, the data of one frame cannot
    tell (a displaced forearm is explained as well by a rejected upper arm and a
    rotated shoulder); the track itself can: the suspect taken first is the one whose
    own vertices jump most against their neighbouring frames (:func:`track_jumps`),
    then the one with the largest residual.

    Returns ``(Q, known, weights, sigma)``: poses refitted (in place of ``Q``'s rows),
    ``known`` updated (a feature at zero weight constrains nothing), the final
    per-feature-frame weights ``(F, n)`` and the noise scale.
    """
    fit = FRAME_FITS[method]
    rms, coords = feature_residuals(model, obs, Q)
    sigma = robust_noise_scale(coords)
    target = np.where(np.isfinite(rms), outlier_weights(rms / sigma, threshold), 1.0)
    weights = np.ones_like(target)
    suspect = np.flatnonzero((target < 1.0).any(1))
    jump = track_jumps(model, obs)
    Q, known = Q.copy(), known.copy()
    fv = model.feature_of_vertex
    n = len(model.order)
    for t in suspect:
        visible = np.isfinite(obs[t]).all(-1)
        w = np.ones(n)
        goal = target[t]
        neighbours = [Q[u] for u in (t - 1, t + 1)
                      if 0 <= u < len(Q) and np.isfinite(Q[u]).all()]
        q_t = Q[t]
        for _ in range(2 * n):
            fresh = (w == 1.0) & (goal < 1.0)
            if fresh.any():                      # the likeliest new suspect only
                cand = np.flatnonzero(fresh)
                worst = cand[np.lexsort((goal[cand], -jump[t, cand]))[0]]
                w = w.copy()
                w[worst] = goal[worst]
            rows = np.flatnonzero(visible & (w[fv] > 0))
            if len(rows) == 0:
                break
            rw = w[fv[rows]]
            candidates = [q_t] + neighbours
            costs = [np.sum(rw * np.sum((model.world(q)[0][rows] - obs[t, rows]) ** 2, -1))
                     for q in candidates]
            q0 = candidates[int(np.argmin(costs))].copy()
            q_t = fit(model, obs[t], rows, q0, q0, row_weight=rw)
            if t > 0 and np.isfinite(Q[t - 1]).all():
                q_t[2] = wrap_near(q_t[2], Q[t - 1, 2])
                q_t[4:] = wrap_near(q_t[4:], Q[t - 1, 4:])
            r_t, _ = feature_residuals(model, obs[t:t + 1], q_t[None])
            goal = np.where(np.isfinite(r_t[0]), outlier_weights(r_t[0] / sigma, threshold), 1.0)
            new_w = np.where(w < 1.0, goal, 1.0)
            if np.allclose(new_w, w, atol=1e-3) and not ((new_w == 1.0) & (goal < 1.0)).any():
                w = new_w
                break
            w = new_w
        Q[t] = q_t
        weights[t] = w
        rows = np.flatnonzero(visible & (w[fv] > 0))
        known[t] = _observed_params(model, rows) if len(rows) else False
    return Q, known, weights, sigma


def _polar_translation(q_all: np.ndarray, r_eps: float) -> tuple[np.ndarray, np.ndarray]:
    """phi and r per frame from the Cartesian translations (docs/thesis.md item 11).

    phi is unwrapped over time; while r < ``r_eps`` (phi meaningless) it keeps the
    previous frame's value, and leading such frames take the first defined phi (0 if
    the root never moves)."""
    tx, ty = q_all[:, 0], q_all[:, 1]
    r = np.hypot(tx, ty)
    phi = np.arctan2(ty, tx)
    defined = r >= r_eps
    if not defined.any():
        return np.zeros_like(r), r
    first = int(np.argmax(defined))
    out = np.empty_like(phi)
    last = phi[first]
    for i in range(len(phi)):
        if defined[i]:
            last = wrap_near(phi[i], last)
        out[i] = last
    return out, r


def _fit_sequence(model: TreeModel, polys: dict[str, np.ndarray], method: str = "least_squares",
                  progress=None):
    """The per-frame fit loop of :func:`fit_tree_poses`.

    Returns ``(Q, known)``: internal vectors ``(F, n_params)`` (NaN where nothing of
    the tree is seen) and which parameters the visible vertices constrain.
    """
    if method not in FIT_METHODS:
        raise ValueError(f"unknown fit method {method!r}; one of {', '.join(FIT_METHODS)}")
    fit = FRAME_FITS[method]
    n_frames = next(iter(polys.values())).shape[0]
    s_all, a_all, d_all = _initial_estimates(model, polys)
    Q = np.full((n_frames, model.n_params), np.nan)
    known = np.zeros((n_frames, model.n_params), bool)
    prev_q = None
    obs_all = model.gather_all(polys)
    frames = range(n_frames) if progress is None else progress(range(n_frames))
    for t in frames:
        obs = obs_all[t]
        visible = np.isfinite(obs).all(-1)
        rows = np.flatnonzero(visible)
        if len(rows) == 0:
            continue
        start = _lcat_start(model, prev_q, s_all[t], a_all[t], d_all[t])
        candidates = [q for q in (start, prev_q) if q is not None]
        if not candidates:
            # the root has not been seen yet and there is no previous pose to start
            # from: treat the frame as unseen (its pose is carried back from the first
            # frame that can be fitted)
            continue
        known[t] = _observed_params(model, rows)
        # start from whichever of the LCAT estimate and the previous pose fits better
        costs = [np.sum((model.world(q)[0][rows] - obs[rows]) ** 2) for q in candidates]
        q0 = candidates[int(np.argmin(costs))]
        prior = prev_q if prev_q is not None else q0
        q = fit(model, obs, rows, q0, prior)
        # keep relative angles on the branch nearest the previous frame
        if prev_q is not None:
            q[2] = wrap_near(q[2], prev_q[2])
            q[4:] = wrap_near(q[4:], prev_q[4:])
        Q[t] = q
        prev_q = q
    return Q, known


def _lcat_sequence(model: TreeModel, polys: dict[str, np.ndarray]) -> np.ndarray:
    """The LCAT initial estimate (7.3) of every frame, each wrapped near the previous
    frame's; NaN rows where nothing of the tree is seen."""
    s_all, a_all, d_all = _initial_estimates(model, polys)
    n_frames = len(s_all)
    Q = np.full((n_frames, model.n_params), np.nan)
    prev = None
    for t in range(n_frames):
        if not np.isfinite(a_all[t]).any():
            continue
        q = _lcat_start(model, prev, s_all[t], a_all[t], d_all[t])
        if q is None:
            continue
        Q[t] = prev = q
    return Q


def _gauss_newton_frames(model: TreeModel, obs: np.ndarray, Q: np.ndarray,
                         iterations: int = 4):
    """Batched Gauss-Newton refinement of every frame's pose at once (vectorised over
    frames, analytic Jacobian, Levenberg damping), from ``Q`` (a good start: the
    previous solution).  ``obs`` is ``(T, V, 2)`` with NaN where hidden.  Returns the
    new ``Q`` and the summed squared residual."""
    vis = np.isfinite(obs).all(-1)                                   # (T, V)
    w = np.repeat(vis, 2, axis=1).astype(np.float64)                 # (T, 2V)
    target = np.where(vis[..., None], obs, 0.0).reshape(len(obs), -1)
    Q = Q.copy()
    ok = np.isfinite(Q).all(1) & vis.any(1)
    Qo, wo, to = Q[ok], w[ok], target[ok]
    D = model.n_params
    ridge = (PRIOR_WEIGHT * model.param_scale) ** 2
    for _ in range(iterations):
        y, _, W = model.world_batch(Qo)
        r = (y.reshape(len(Qo), -1) - to) * wo
        J = model.jacobian_batch(Qo, y, W) * wo[..., None]
        Jt = J.swapaxes(1, 2)
        JtJ = Jt @ J + np.diag(ridge)[None]
        g = (Jt @ r[..., None])[..., 0]
        damp = 1e-9 * np.trace(JtJ, axis1=1, axis2=2)[:, None, None] * np.eye(D)[None]
        Qo = Qo - np.linalg.solve(JtJ + damp, g[..., None])[..., 0]
    y, _, _ = model.world_batch(Qo)
    r = (y.reshape(len(Qo), -1) - to) * wo
    Q[ok] = Qo
    return Q, float(np.sum(r ** 2))


def _solve_geometry(model: TreeModel, obs: np.ndarray, Q: np.ndarray):
    """Pivots and reference vertices that best fit the tracks given the poses ``Q``.

    With every pose fixed, a vertex's world position is linear in the frame-1
    geometry (docs/thesis.md item 12 unrolled): ``y = A_f x + b_0 + sum_j (A_parent(j) - A_j)
    P_j`` over the joints j on the path to feature f, with ``A_i = s R(Theta_i)`` and
    ``b_0 = c + t - A_0 c``.  One linear least-squares solve over all frames gives
    every reference vertex ``x`` and pivot ``P``; a tiny ridge keeps a joint that
    never rotates (pivot undefined) where it was.  ``obs`` is ``(T, V, 2)``.
    """
    n, V = len(model.order), len(model.reference)
    ok = np.isfinite(Q).all(1)
    Q, obs = Q[ok], obs[ok]
    vis = np.isfinite(obs).all(-1).astype(np.float64)                # (T, V)
    Theta = np.concatenate([Q[:, 2:3], Q[:, 4:]], 1) @ model.anc.T
    A = Q[:, 3][:, None, None, None] * _rot(Theta)                   # (T, n, 2, 2)
    c = model.centroid
    b0 = c + Q[:, 0:2] - np.einsum("tij,j->ti", A[:, 0], c)          # (T, 2)
    C = A[:, model.parent[1:]] - A[:, 1:]                            # (T, n-1, 2, 2)
    f = model.feature_of_vertex
    on = model.anc[:, 1:]                                            # (n, n-1) joints on path
    r = np.where(vis[..., None] > 0, obs - b0[:, None, :], 0.0)      # (T, V, 2)
    # normal equations, with the reference vertices x eliminated (Schur complement):
    #   a_v x_v + B_v P = g_v,   sum_v B_v^T x_v + N P = h
    a_v = vis.T @ (Q[:, 3] ** 2)                                     # (V,)  sum s^2
    H = np.einsum("tiba,tjbc,ij->tijac", A, C, on, optimize=True)                   # A_i^T C_j on the path
    B = np.einsum("tv,tvjac->vajc", vis, H[:, f]).reshape(V, 2, 2 * (n - 1))
    m = np.stack([vis[:, f == i].sum(1) for i in range(n)], 1)       # (T, n) visible count
    N = np.einsum("ti,ij,ik,tjba,tkbc->jakc", m, on, on, C, C, optimize=True).reshape(2 * (n - 1), 2 * (n - 1))
    g = np.einsum("tvba,tvb->va", A[:, f], r)                        # (V, 2)
    h = np.einsum("vj,tjba,tvb->ja", on[f], C, r).ravel()
    seen = a_v > 0
    inv_a = np.where(seen, 1.0 / np.where(seen, a_v, 1.0), 0.0)
    S = N - np.einsum("vaj,vak->jk", B, B * inv_a[:, None, None])
    rhs = h - np.einsum("vaj,va->j", B, g * inv_a[:, None])
    current = model.pivot[1:].ravel()
    ridge = 1e-9 * max(np.trace(S) / max(len(S), 1), 1e-12)
    P = np.linalg.solve(S + ridge * np.eye(len(S)), rhs + ridge * current)
    x = (g - np.einsum("vaj,j->va", B, P)) * inv_a[:, None]
    x[~seen] = model.reference[~seen]
    return x, P.reshape(n - 1, 2)


def refined_fit_residual(model: TreeModel, polys: dict[str, np.ndarray],
                         iterations: int = 4) -> float:
    """Summed squared vertex residual of an articulated structure once its geometry
    is refined too: alternate the pose fit of every frame (batched Gauss-Newton) and
    the linear solve of the pivots and reference shapes (:func:`_solve_geometry`), a
    small bundle adjustment.

    RecoverStructure compares candidate trees with it: with the pivots as estimated
    pair by pair, a true joint's pivot error (about a pixel at a pixel of noise) costs
    as much residual as a wrong but nearly static joint's model error; refined, each
    tree is scored at its own best geometry, so the comparison is a likelihood ratio
    between structures.
    """
    obs = model.gather_all(polys)
    Q, ssr = _gauss_newton_frames(model, obs, _lcat_sequence(model, polys), iterations=6)
    m = model
    for _ in range(iterations):
        m = m.with_geometry(*_solve_geometry(m, obs, Q))
        Q, ssr = _gauss_newton_frames(m, obs, Q, iterations=2)
    return ssr


FILL_METHODS = ("low_rank", "linear")


def fit_tree_poses(model: TreeModel, polys: dict[str, np.ndarray], method: str = "least_squares",
                   progress=None, outlier_threshold: float = OUTLIER_THRESHOLD,
                   fill: str = "low_rank", info: dict | None = None) -> np.ndarray:
    """Pose vectors (eq. 7.25) of one tree in every frame, ``(F, n_params)``.

    Per frame: the initial estimate from the LCATs (7.3) or the previous frame's pose,
    whichever fits better, then ``least_squares`` (Levenberg-Marquardt with the
    analytic Jacobian of :class:`TreeModel`, warm-started) or ``nelder_mead`` (the
    thesis).  Only visible vertices give residuals.

    Then the robust pass (unless ``outlier_threshold`` is 0): each feature's residual
    in each frame is measured in noise scales of the whole sequence (MAD of the
    residuals, :func:`robust_noise_scale`) and the frames where one passes half the
    threshold are refitted with :func:`outlier_weights` by iteratively reweighted
    least squares (:func:`_robust_refit`); a feature-frame at zero weight constrains
    nothing.

    Parameters no visible (and trusted) vertex constrains, a hidden branch or a
    rejected feature, are filled by :func:`fill_hidden_components` (``fill=
    "low_rank"``: the pose space's principal modes fitted to the visible components,
    or linear interpolation where validation on the data prefers it) or linearly over
    time (``fill="linear"``); a frame where nothing of the tree is seen is
    interpolated linearly and carried at the ends of the sequence.  Frames before the
    root is first seen count as unseen (there is no start for the fit).  All angles
    are unwrapped over time; phi follows docs/thesis.md item 11.

    ``info``, if given, receives ``noise_scale``, ``weights`` ``(F, n)`` and ``fill``
    (what :func:`fill_hidden_components` chose).
    """
    if fill not in FILL_METHODS:
        raise ValueError(f"unknown fill {fill!r}; one of {', '.join(FILL_METHODS)}")
    Q, known = _fit_sequence(model, polys, method, progress)
    if not known.any():
        return Q
    weights = np.ones((len(Q), len(model.order)))
    sigma = None
    if outlier_threshold and outlier_threshold > 0:
        Q, known, weights, sigma = _robust_refit(model, model.gather_all(polys), Q, known,
                                                 float(outlier_threshold), method)
    Q = np.where(known, Q, np.nan)
    if fill == "low_rank":
        Q, fill_info = fill_hidden_components(Q, known, model.param_scale)
    else:
        Q, fill_info = _fill_unobserved(Q, known), {"method": "linear", "rank": 0}
    if info is not None:
        info.update(noise_scale=sigma, weights=weights, fill=fill_info)
    r_eps = 1e-6 * model.size
    phi, r = _polar_translation(Q, r_eps)
    out = np.column_stack([phi, r, np.unwrap(Q[:, 2]), Q[:, 3],
                           np.unwrap(Q[:, 4:], axis=0) if Q.shape[1] > 4 else Q[:, 4:]])
    return out


def fit_poses(tracks, skeleton: Skeleton, method: str = "least_squares", progress=None,
              outlier_threshold: float = OUTLIER_THRESHOLD, fill: str = "low_rank"):
    """Fit the pose vectors of every tree of ``skeleton`` to ``tracks`` (7.3, eq. 7.25).

    Returns :class:`~nodegraph.graph.types.Poses` with labels from :func:`pose_labels`,
    ``frames = tracks.frames`` and ``layers`` the tracks' per-frame layers of the
    skeleton's features.  ``annotations["fit"]`` records the robust pass and the fill
    (see :func:`fit_tree_poses`): ``noise_scale`` per tree root (px), ``outliers``
    (feature -> frames given zero weight: their angles are filled, not measured),
    ``down_weighted`` (feature -> frames with a weight between 0 and 1) and ``fill``
    per tree root.  Raises ``InputDataError`` if a skeleton feature is missing from
    the tracks or a tree is never visible.
    """
    missing = [f for f in skeleton.features if f not in tracks.polygons]
    if missing:
        raise InputDataError(f"the tracks lack skeleton features {', '.join(missing)}")
    for f in skeleton.features:
        nv = len(skeleton.features[f].reference)
        if tracks.polygons[f].shape[1] != nv:
            raise InputDataError(
                f"feature {f!r} has {tracks.polygons[f].shape[1]} vertices in the tracks "
                f"but {nv} in the skeleton's reference")
    blocks = []
    notes = {"noise_scale": {}, "outliers": {}, "down_weighted": {}, "fill": {}}
    frame_numbers = np.asarray(tracks.frames)
    for tree in skeleton.trees:
        model = TreeModel(skeleton, tree)
        info: dict = {}
        vals = fit_tree_poses(model, tracks.polygons, method=method, progress=progress,
                              outlier_threshold=outlier_threshold, fill=fill, info=info)
        if not np.isfinite(vals).all():
            raise InputDataError(f"tree rooted at {tree.root!r} is never visible in the tracks")
        blocks.append(vals)
        if info.get("noise_scale") is not None:
            notes["noise_scale"][tree.root] = float(info["noise_scale"])
        for f, w in zip(model.order, info.get("weights", np.ones((len(vals), 0))).T):
            if (w == 0).any():
                notes["outliers"][f] = [int(n) for n in frame_numbers[w == 0]]
            part = (w > 0) & (w < 1)
            if part.any():
                notes["down_weighted"][f] = [int(n) for n in frame_numbers[part]]
        if "fill" in info:
            notes["fill"][tree.root] = info["fill"]
    values = np.concatenate(blocks, axis=1) if blocks else np.zeros((tracks.n_frames, 0))
    layers = {f: np.asarray(tracks.layers[f]) for f in skeleton.features}
    return Poses(values=values, labels=tuple(pose_labels(skeleton)), skeleton=skeleton,
                 frames=tracks.frames, layers=layers, annotations={"fit": notes})


def poses_to_tracks(poses, skeleton: Skeleton | None = None):
    """Polygons of every feature at each pose by forward kinematics (docs/thesis.md item 12).

    The exact inverse of :func:`fit_poses` on noise-free data, so edited poses become
    edited polygons.  Every feature is produced in every frame (poses carry no
    visibility); layers come from ``poses.layers`` where it has the feature, else the
    skeleton's layer; ``frames = poses.frames``; image size from the skeleton.
    """
    skeleton = poses.skeleton if skeleton is None else skeleton
    polys = forward_kinematics(skeleton, poses.values, poses.labels)
    n = len(poses.frames)
    layers = {}
    for f in polys:
        lay = None if poses.layers is None else poses.layers.get(f)
        if lay is None or len(lay) != n:
            lay = np.full(n, skeleton.features[f].layer)
        layers[f] = lay
    ordered = {f: polys[f] for f in skeleton.features if f in polys}
    return Tracks(frames=poses.frames, image_size=skeleton.image_size, polygons=ordered,
                  layers=layers)


# ============================================================================ nodes

from ..graph.node import Input, Node, Output, Param  # noqa: E402


class FitPose(Node):
    """Fit the pose vector of eq. 7.25 to the tracked polygons of every frame (7.3).

    Initial estimate from the per-feature LCATs, then a least-squares fit of the
    articulated skeleton to the visible vertices (docs/thesis.md items 11-13).
    """

    version = 2
    inputs = (Input("tracks", Tracks, "tracked polygons of the subject's parts"),
              Input("skeleton", Skeleton, "articulated structure from RecoverStructure"))
    outputs = (Output("poses", Poses, "one pose vector per frame, labelled per component; "
                      "annotations['fit'] lists the feature-frames rejected as tracker "
                      "glitches"),)
    params = (Param("method", "str", "least_squares",
                    "optimiser: least_squares (Levenberg-Marquardt, warm-started) or "
                    "nelder_mead (the thesis's)", choices=FIT_METHODS),
              Param("outlier_threshold", "float", OUTLIER_THRESHOLD,
                    "a feature whose RMS residual in a frame passes this many noise "
                    "scales (MAD of the sequence's residuals) gets zero weight there, "
                    "its angle filled like a hidden one; down-weighting starts at half "
                    "of it; 0 turns the robust pass off", min=0.0),
              Param("fill", "str", "low_rank",
                    "hidden angles: low_rank (the pose space's principal modes fitted "
                    "to the visible components, rank chosen by validation) or linear "
                    "(interpolation over time)", choices=FILL_METHODS))

    def compute(self, ctx, tracks, skeleton):
        p = ctx.params
        poses = fit_poses(tracks, skeleton, method=p["method"],
                          progress=lambda frames: ctx.progress(frames, desc="FitPose"),
                          outlier_threshold=p["outlier_threshold"], fill=p["fill"])
        outliers = poses.annotations["fit"]["outliers"]
        if outliers:
            ctx.warn("tracker glitches rejected (angles filled): " + ", ".join(
                f"{f} in {len(fr)} frame{'s' if len(fr) > 1 else ''}"
                for f, fr in outliers.items()))
        return {"poses": poses}


class PoseToTracks(Node):
    """Re-synthesise the polygons from pose vectors by forward kinematics (7.3)."""

    version = 2
    inputs = (Input("poses", Poses, "pose vectors and the skeleton they belong to"),)
    outputs = (Output("tracks", Tracks, "the polygons of every feature at each pose"),)
    params = ()

    def compute(self, ctx, poses):
        return {"tracks": poses_to_tracks(poses)}
