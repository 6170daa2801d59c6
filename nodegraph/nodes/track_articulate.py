"""Articulated consensus of tracked parts: the joints hold the tracks together (issue 19).

Each part is tracked on its own (nodegraph/nodes/tracking.py), so a part whose texture
is plain, or matches what is behind it (dark shorts in front of a dark tree), can be
followed *confidently and wrongly*: its own correlation stays high while it slides,
turns or shrinks off the limb.  Its neighbours usually know better: a thigh hangs from
the pelvis at the hip and carries the shin at the knee, so a well-followed torso and
shin fix where the thigh must be.  This is the thesis's remark in 7.3 that the doll
"imposes physical constraints to further refine the accuracy of tracked polygons"
(docs/thesis.md, item 7), applied before the doll is recovered: the joints come from
the key shapes themselves.

Three steps, each a plain function below:

1. :func:`joint_pivots`: for every pair of parts whose key polygons touch (the
   candidates of tracking.feature_neighbours), the image point the two parts share.
   Where the keys move the pair relative to each other (two or more keys with a turn or
   a change of scale between the parts), the pivot is the point their relative motion
   between the keys leaves fixed -- the thesis's pivot condition (docs/thesis.md, item 3:
   ``A_f x = A_g x``) solved on the exact roto -- with the place where the polygons meet
   as a weak prior; where the keys do not determine it (one key, or parts that keep
   their angle), it is solved the same way over the first pass's tracked frames with
   Cauchy weights, so frames where one of the two was lost or wrong do not count.
2. :func:`joint_tree`: the pairs become a forest (Kruskal on each pair's median joint
   residual relative to the parts' size): a part hangs from one neighbour per joint,
   and two thighs that touch at the crotch, both hanging from the pelvis, are not
   joined to each other as well.
3. :class:`ArticulatedSolver`: at every frame, all parts' similarities are solved
   together -- each part's tracked polygon is a measurement, each joint of the forest a
   (nearly hard) constraint ``S_f(x) = S_g(x)`` -- by iteratively reweighted least
   squares with Cauchy weights on each part's residual, the scale estimated from all
   frames' residuals.  A part that disagrees with its joined neighbours is down-
   weighted and placed by its joints (a part held at two joints, hip and knee, is fixed
   by them, scale included); parts that agree barely move.  The correction is applied as
   a similarity to the tracked polygon, so affine and perspective tracks keep their own
   shape.  Key frames are never changed (a key measurement has overwhelming weight), so
   tracks still pass through every key.

Measured (benchmarks/track_real.py on data/jumping_jacks/, docs/tracking.md): see there.
"""

from __future__ import annotations

import numpy as np

from .tracking import _radius, fit_warp

#: the relative weight of a joint against one part's mean squared vertex residual: the
#: joints are the doll's, so they are all but hard; a finite weight keeps the normal
#: equations well conditioned
JOINT_WEIGHT = 100.0

#: the least robust weight (keeps every normal matrix invertible)
MIN_WEIGHT = 1e-6


def cauchy(r: float, c: float) -> float:
    """Cauchy's IRLS weight of a residual ``r`` at scale ``c``, floored at MIN_WEIGHT."""
    return max(1.0 / (1.0 + (r / c) ** 2), MIN_WEIGHT)


def similarity_params(P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """The least-squares similarity ``(a, b, tx, ty)``, ``Q ~ [[a, -b], [b, a]] P + t``,
    over the rows where both are finite (tracking.fit_warp's); NaN if fewer than two."""
    if (np.isfinite(P).all(1) & np.isfinite(Q).all(1)).sum() < 2:
        return np.full(4, np.nan)
    H = fit_warp(P, Q, "similarity")
    return np.array([H[0, 0], H[1, 0], H[0, 2], H[1, 2]])


def similarity_matrix(p) -> np.ndarray:
    """The 3x3 matrix of similarity parameters ``(a, b, tx, ty)``."""
    a, b, tx, ty = p
    return np.array([[a, -b, tx], [b, a, ty], [0.0, 0.0, 1.0]])


def similarity_rows(x: np.ndarray) -> np.ndarray:
    """``J`` with ``S(x) = J @ (a, b, tx, ty)``: (N, 2, 4) for points (N, 2)."""
    x = np.atleast_2d(np.asarray(x, np.float64))
    o, z = np.ones(len(x)), np.zeros(len(x))
    return np.stack([np.stack([x[:, 0], -x[:, 1], o, z], -1),
                     np.stack([x[:, 1], x[:, 0], z, o], -1)], 1)


def _relative(Mf, Mg):
    """``(R, t)`` with ``Mf x - Mg x = R x + t`` for 3x3 similarities (T, 3, 3)."""
    D = Mf - Mg
    return D[:, :2, :2], D[:, :2, 2]


def solve_pivot(Mf, Mg, weights, prior, prior_sigma):
    """The point ``x`` minimising ``sum_t w_t |Mf_t x - Mg_t x|^2 + |x - prior|^2 /
    prior_sigma^2`` (thesis 7.2.1, the pivot condition, as a least-squares problem with
    a prior), and the information the data alone carry about it (the smaller
    eigenvalue of their normal matrix)."""
    R, t = _relative(Mf, Mg)
    w = np.asarray(weights, np.float64)
    H = np.einsum("t,tji,tjk->ik", w, R, R)
    h = -np.einsum("t,tji,tj->i", w, R, t)
    info = float(np.linalg.eigvalsh(H)[0]) if len(w) else 0.0
    Hp = H + np.eye(2) / prior_sigma ** 2
    x = np.linalg.solve(Hp, h + np.asarray(prior, np.float64) / prior_sigma ** 2)
    return x, info


def pivot_residuals(R, t, x) -> np.ndarray:
    """``|R_t x + t_t|`` (T,): how far apart two parts put the point ``x`` at each frame,
    ``(R, t)`` their :func:`_relative` motion."""
    return np.linalg.norm(np.einsum("tij,j->ti", R, x) + t, axis=1)


def robust_pivot(Mf, Mg, x, prior, prior_sigma, size, iterations):
    """:func:`solve_pivot` by iteratively reweighted least squares from ``x``: Cauchy
    weights on each frame's residual, their scale from the residuals' median (at least
    0.005 times the parts' ``size``), so frames where one of the two parts was lost or
    wrong do not count.  Returns ``(pivot, residuals (T,) at it)``."""
    R, t = _relative(Mf, Mg)
    for _ in range(iterations):
        res = pivot_residuals(R, t, x)
        s = max(1.4826 * float(np.median(res)), 0.005 * size)
        w = 1.0 / (1.0 + (res / (2.385 * s)) ** 2) / s ** 2
        x, _ = solve_pivot(Mf, Mg, w, prior, prior_sigma)
    return x, pivot_residuals(R, t, x)


def _from_key(M, k):
    """Similarities ``M`` (T, 3, 3) re-based to start from key frame ``k``'s image."""
    return M @ np.linalg.inv(M[k])


def joint_pivots(matrices: dict, key_frames: dict, pairs: dict, sizes: dict,
                 key_sigma: float = 0.05, prior_sigma: float = 0.5,
                 iterations: int = 10) -> dict:
    """Each candidate joint's pivot, in the image of a key frame both parts share.

    ``matrices[f]`` is ``(T, 3, 3)``: part ``f``'s similarity from its reference polygon
    to each frame (NaN where lost), ``key_frames[f]`` the frame indices of its keys,
    ``pairs[(f, g)]`` ``(prior point, shared key k)``: where the key polygons meet at
    ``k``; ``sizes[f]`` the part's size (px).  The keys' roto is trusted to
    ``key_sigma`` x the smaller part's size, the prior to ``prior_sigma`` x it.
    Returns ``{(f, g): (point in k's image, k, source)}``, source ``"keys"`` or
    ``"tracks"`` (see the module docstring).
    """
    out = {}
    for (f, g), (prior, k) in pairs.items():
        r = min(sizes[f], sizes[g])
        Mf, Mg = _from_key(matrices[f], k), _from_key(matrices[g], k)
        both = np.isfinite(Mf).all((1, 2)) & np.isfinite(Mg).all((1, 2))
        keys = np.array(sorted(set(key_frames[f]) & set(key_frames[g])), int)
        sk, sp = key_sigma * r, prior_sigma * r
        x, info = solve_pivot(Mf[keys], Mg[keys], np.full(len(keys), 1 / sk ** 2), prior, sp)
        rows = np.nonzero(both)[0]
        if info > 1 / sp ** 2 or len(rows) == 0:
            out[(f, g)] = (x, k, "keys")
            continue
        x, _ = robust_pivot(Mf[rows], Mg[rows], x, prior, sp, r, iterations)
        out[(f, g)] = (x, k, "tracks")
    return out


def joint_residuals(matrices: dict, pivots: dict) -> dict:
    """``{(f, g): (T,)}``: how far apart the two parts put their shared pivot at each
    frame (px; NaN where either is lost)."""
    out = {}
    for (f, g), (x, k, _) in pivots.items():
        R, t = _relative(_from_key(matrices[f], k), _from_key(matrices[g], k))
        out[(f, g)] = pivot_residuals(R, t, x)
    return out


def joint_tree(residuals: dict, sizes: dict, key_frames: dict) -> list:
    """The candidate joints reduced to a forest: Kruskal's algorithm on each pair's
    median residual over its non-key frames relative to the smaller part's size, so of
    three parts that all touch, the two best-fitting joints are kept.  A pair never
    both tracked outside the keys is left out."""
    cost = {}
    for pair, res in residuals.items():
        f, g = pair
        keys = set(key_frames[f]) | set(key_frames[g])
        vals = [v for t, v in enumerate(res) if t not in keys and np.isfinite(v)]
        if not vals:
            # never both tracked outside the keys: nothing says they are joined (and
            # the joint could never be used), so it must not take a real joint's place
            continue
        cost[pair] = np.median(vals) / max(min(sizes[f], sizes[g]), 1e-9)
    root = {}

    def find(a):
        while root.get(a, a) != a:
            a = root[a]
        return a

    kept = []
    for pair in sorted(cost, key=lambda p: (cost[p], p)):
        a, b = find(pair[0]), find(pair[1])
        if a != b:
            root[a] = b
            kept.append(pair)
    return kept


class ArticulatedSolver:
    """One frame's part similarities solved together under the joints (module doc).

    ``references[f]`` is the reference polygon part ``f``'s similarities start from,
    ``joints`` the forest's pairs, ``pivots[(f, g)]`` ``(x_f, x_g)``: the joint in each
    part's reference coordinates.  Each part's similarity acts on its reference
    polygon's own normalised coordinates ``u = (x - centre) / size``, so the normal
    equations of parts far from the image origin stay well conditioned; parts that are
    fixed (at a key frame) are constants, not unknowns.  ``scale`` is the Cauchy scale
    of the residuals (px; :meth:`plain` gives what to estimate it from).  ``held``
    ``{f: weight}`` holds part ``f``'s measured scale with that weight (against the
    joints' JOINT_WEIGHT; not robust: the tracker held it, tracking.trunk_of), so
    the joints move its position and turn and its neighbours, not its size.
    """

    def __init__(self, references: dict, joints: list, pivots: dict, scale: float = 1.0,
                 iterations: int = 12, held: dict | None = None):
        self.names = list(references)
        self.held = dict(held or {})
        self.joints = list(joints)
        self.scale, self.iterations = scale, iterations
        self.centre = {n: references[n].mean(0) for n in self.names}
        self.size = {n: max(_radius(references[n]), 1e-9) for n in self.names}
        self.unit = {n: self.norm(n, references[n]) for n in self.names}
        # in normalised coordinates (centred, unit RMS radius) the vertices' mean
        # squared residual from a similarity q is |q - q_meas|^2: JtJ is the identity
        self.jointJ = {(f, g): (similarity_rows(self.norm(f, pivots[(f, g)][0]))[0],
                                similarity_rows(self.norm(g, pivots[(f, g)][1]))[0])
                       for f, g in self.joints}

    def norm(self, n, x):
        return (np.asarray(x, np.float64) - self.centre[n]) / self.size[n]

    def measure(self, polys_t: dict) -> dict:
        """``{f: q}``: each measured polygon's similarity of the normalised reference."""
        out = {}
        for n in self.names:
            p = polys_t.get(n)
            if p is not None and np.isfinite(p).all():
                out[n] = similarity_params(self.unit[n], p)
        return out

    def _solve(self, q_meas, fixed, weights):
        """The weighted least-squares solution: ``{f: (q, (turn residual, position
        residual))}`` for the free measured parts.

        The residual splits into the turn-and-scale part (a, b) and the position part
        (tx, ty), each with its own robust weight: a forearm gone astray along its
        elbow keeps its own turn (only its position is overruled: it is moved back
        onto the elbow, not swung there about its far end), a thigh shrunk and turned
        off the limb loses both, and its hip and knee place it."""
        free = [n for n in q_meas if n not in fixed]
        index = {n: i for i, n in enumerate(free)}
        N = 4 * len(free)
        if not N:
            return {}
        H = np.zeros((N, N))
        h = np.zeros(N)
        for n in free:
            i = 4 * index[n]
            W = np.diag(np.repeat(weights.get(n, (1.0, 1.0)), 2))
            H[i:i + 4, i:i + 4] += W
            h[i:i + 4] += W @ q_meas[n]
            if self.held.get(n, 0) > 0:
                # (a, b) is the scale times the turn's (cos, sin): the scale is the
                # component along the measured (a, b), the turn the one across it
                ab = q_meas[n][:2]
                u = ab / max(np.hypot(*ab), 1e-12)
                Uh = self.held[n] * np.outer(u, u)
                H[i:i + 2, i:i + 2] += Uh
                h[i:i + 2] += Uh @ ab
        for pair in self.joints:
            f, g = pair
            if f not in q_meas or g not in q_meas:
                continue
            # JOINT_WEIGHT |Jf q_f - Jg q_g|^2 (px^2, like the measurements)
            Jf, Jg = self.jointJ[pair]
            for a, Ja, b, Jb in ((f, Jf, g, Jg), (g, Jg, f, Jf)):
                if a not in index:
                    continue
                i = 4 * index[a]
                H[i:i + 4, i:i + 4] += JOINT_WEIGHT * Ja.T @ Ja
                if b in index:
                    j = 4 * index[b]
                    H[i:i + 4, j:j + 4] -= JOINT_WEIGHT * Ja.T @ Jb
                else:
                    h[i:i + 4] += JOINT_WEIGHT * Ja.T @ (Jb @ q_meas[b])
        sol = np.linalg.lstsq(H, h, rcond=1e-12)[0]
        out = {}
        for n in free:
            q = sol[4 * index[n]: 4 * index[n] + 4]
            d = q - q_meas[n]
            out[n] = (q, (float(np.hypot(d[0], d[1])), float(np.hypot(d[2], d[3]))))
        return out

    def plain(self, polys_t: dict, fixed=()) -> list:
        """The residuals of the unweighted solve (what the scale is estimated from)."""
        return [r for _, rr in self._solve(self.measure(polys_t), set(fixed), {}).values()
                for r in rr]

    def frame(self, polys_t: dict, fixed=()) -> dict:
        """``{f: (corrected polygon, weight)}`` for the free measured parts of one frame
        (``polys_t[f]`` a polygon or None; ``fixed`` the parts not to move).  The
        correction is a similarity applied to the tracked polygon, so an affine or
        perspective track keeps its own shape; the weight is the part's final robust
        weight (1: agreed with its joints; near 0: overruled)."""
        q_meas = self.measure(polys_t)
        fixed = set(fixed)
        sol = self._solve(q_meas, fixed, {})
        c = self.scale
        # graduated: the plain solve spreads one part's error over its neighbours, so
        # the Cauchy scale starts at the frame's largest residual and halves down to
        # c; weights from c at once would distrust every part of a bad frame alike
        ck = max([r for _, rr in sol.values() for r in rr] + [c])
        for _ in range(self.iterations + 3):
            ck = max(0.5 * ck, c)
            w = {n: tuple(cauchy(r, ck) for r in rr) for n, (_, rr) in sol.items()}
            sol = self._solve(q_meas, fixed, w)
        out = {}
        for n, (q, rr) in sol.items():
            D = similarity_matrix(q) @ np.linalg.inv(similarity_matrix(q_meas[n]))
            p = np.asarray(polys_t[n], np.float64)
            out[n] = (p @ D[:2, :2].T + D[:2, 2], min(cauchy(r, c) for r in rr))
        return out


def residual_scale(residuals, sizes) -> float:
    """The Cauchy scale (95% efficiency, 2.385 sigma) of plain-solve residuals, sigma
    from their median absolute value, floored at 0.5% of the parts' median size."""
    floor = 0.005 * float(np.median(list(sizes)))
    return max(2.385 * 1.4826 * float(np.median(residuals)) if len(residuals) else 0.0, floor)


def articulation(polygons: dict, keys: dict, neighbours: dict, meeting_points: dict,
                 held: dict | None = None):
    """The joints of a set of tracks: pivots, forest and a solver (module docstring).

    ``polygons[f]`` ``(T, V, 2)``; ``keys[f]`` ``{frame index: polygon}``;
    ``neighbours`` and ``meeting_points`` as tracking.feature_neighbours and
    tracking.feature_joints give them, ``held`` the parts whose scale the solver holds
    (:class:`ArticulatedSolver`).  Returns ``(solver, joints)``: an
    :class:`ArticulatedSolver` with the scale estimated from these tracks, and
    ``joints`` ``[(f, g, pivot, key frame, source)]``, the pivot in that key's image.
    """
    names = list(polygons)
    ref_frame = {n: min(keys[n]) for n in names}
    references = {n: np.asarray(keys[n][ref_frame[n]], np.float64) for n in names}
    key_frames = {n: sorted(keys[n]) for n in names}
    T = len(next(iter(polygons.values())))
    matrices = {}
    for n in names:
        M = np.full((T, 3, 3), np.nan)
        for t in range(T):
            p = similarity_params(references[n], polygons[n][t])
            if np.isfinite(p).all():
                M[t] = similarity_matrix(p)
        matrices[n] = M
    sizes = {n: _radius(references[n]) for n in names}
    pairs = {}
    for f in names:
        for g in neighbours.get(f, ()):
            if (g, f) in pairs or f == g:
                continue
            for k in sorted(set(keys[f]) & set(keys[g])):
                point = meeting_points.get((f, g, k), meeting_points.get((g, f, k)))
                if point is not None:
                    pairs[(f, g)] = (np.asarray(point, np.float64), k)
                    break
    pivots = joint_pivots(matrices, key_frames, pairs, sizes)
    residuals = joint_residuals(matrices, pivots)
    joints = joint_tree(residuals, sizes, key_frames)
    in_refs = {}
    for f, g in joints:
        y, k, _ = pivots[(f, g)]
        yh = np.r_[y, 1.0]
        in_refs[(f, g)] = (np.linalg.solve(matrices[f][k], yh)[:2],
                           np.linalg.solve(matrices[g][k], yh)[:2])
    solver = ArticulatedSolver(references, joints, in_refs, held=held)
    plain = [r for t in range(T) for r in solver.plain(
        {n: polygons[n][t] for n in names}, {n for n in names if t in keys[n]})]
    solver.scale = residual_scale(plain, sizes.values())
    return solver, [(f, g) + pivots[(f, g)] for f, g in joints]


def articulate_tracks(polygons: dict, keys: dict, neighbours: dict, meeting_points: dict,
                      held: dict | None = None):
    """The whole post-pass: :func:`articulation` of the tracks, then every frame
    through its solver (key frames fixed, lost frames left NaN).  Returns
    ``(polygons, weights, joints)``; ``weights[f]`` ``(T,)`` each part's final robust
    weight (1: agreed with its joints; near 0: overruled)."""
    solver, joints = articulation(polygons, keys, neighbours, meeting_points, held)
    names = list(polygons)
    T = len(next(iter(polygons.values())))
    out = {n: polygons[n].copy() for n in names}
    weights = {n: np.ones(T) for n in names}
    for t in range(T):
        polys_t = {n: polygons[n][t] for n in names}
        for n, (p, w) in solver.frame(polys_t, {n for n in names if t in keys[n]}).items():
            out[n][t], weights[n][t] = p, w
    return out, weights, joints
