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
3. :func:`articulated_consensus`: at every frame, all parts' similarities are solved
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
    over the rows where both are finite; NaN if fewer than two."""
    ok = np.isfinite(P).all(1) & np.isfinite(Q).all(1)
    if ok.sum() < 2:
        return np.full(4, np.nan)
    P, Q = np.asarray(P, np.float64)[ok], np.asarray(Q, np.float64)[ok]
    pc, qc = P.mean(0), Q.mean(0)
    A, B = P - pc, Q - qc
    n = max((A ** 2).sum(), 1e-12)
    a = (A * B).sum() / n
    b = (A[:, 0] * B[:, 1] - A[:, 1] * B[:, 0]).sum() / n
    t = qc - np.array([a * pc[0] - b * pc[1], b * pc[0] + a * pc[1]])
    return np.array([a, b, t[0], t[1]])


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


def _size(p: np.ndarray) -> float:
    """RMS distance of a polygon's vertices from their mean."""
    p = p[np.isfinite(p).all(1)]
    return float(np.sqrt(((p - p.mean(0)) ** 2).sum(1).mean())) if len(p) else 0.0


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
        R, t = _relative(Mf[rows], Mg[rows])
        for _ in range(iterations):
            res = np.linalg.norm(np.einsum("tij,j->ti", R, x) + t, axis=1)
            s = max(1.4826 * np.median(res), 0.005 * r)
            w = 1.0 / (1.0 + (res / (2.385 * s)) ** 2) / s ** 2
            x, _ = solve_pivot(Mf[rows], Mg[rows], w, prior, sp)
        out[(f, g)] = (x, k, "tracks")
    return out


def joint_residuals(matrices: dict, pivots: dict) -> dict:
    """``{(f, g): (T,)}``: how far apart the two parts put their shared pivot at each
    frame (px; NaN where either is lost)."""
    out = {}
    for (f, g), (x, k, _) in pivots.items():
        R, t = _relative(_from_key(matrices[f], k), _from_key(matrices[g], k))
        out[(f, g)] = np.linalg.norm(np.einsum("tij,j->ti", R, x) + t, axis=1)
    return out


def joint_tree(pivots: dict, residuals: dict, sizes: dict, key_frames: dict) -> list:
    """The candidate joints reduced to a forest: Kruskal's algorithm on each pair's
    median residual over its non-key frames relative to the smaller part's size, so of
    three parts that all touch, the two best-fitting joints are kept."""
    cost = {}
    for pair, res in residuals.items():
        f, g = pair
        keys = set(key_frames[f]) | set(key_frames[g])
        vals = [v for t, v in enumerate(res) if t not in keys and np.isfinite(v)]
        cost[pair] = (np.median(vals) if vals else 0.0) / max(min(sizes[f], sizes[g]), 1e-9)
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


def articulated_consensus(polygons: dict, references: dict, key_frames: dict,
                          joints: list, pivots: dict, iterations: int = 12):
    """Every frame's part similarities solved together under the joints (module doc).

    ``polygons[f]`` ``(T, V, 2)`` tracked (NaN where lost), ``references[f]`` the
    reference polygon the similarities start from, ``key_frames[f]`` its key frames,
    ``joints`` the forest's pairs, ``pivots[(f, g)]`` ``(x_f, x_g)``: the joint in
    each part's reference coordinates.  Returns ``(new polygons, weights)``: the
    corrected tracks (lost frames stay NaN, key frames unchanged) and each part's final
    robust weight per frame (1: agreed with its joints; near 0: overruled).

    Each part's similarity acts on its reference polygon's own normalised coordinates
    ``u = (x - centre) / size``, so the normal equations of parts far from the image
    origin stay well conditioned; parts at a key frame are constants, not unknowns.
    """
    names = list(polygons)
    T = len(next(iter(polygons.values())))
    centre = {n: references[n].mean(0) for n in names}
    size = {n: max(_size(references[n]), 1e-9) for n in names}

    def norm(n, x):
        return (np.asarray(x, np.float64) - centre[n]) / size[n]

    # similarity of the normalised coordinates: S(x) = J(u) q
    q_meas = {}
    for n in names:
        q = np.full((T, 4), np.nan)
        for t in range(T):
            q[t] = similarity_params(norm(n, references[n]), polygons[n][t])
        q_meas[n] = q
    refJ = {n: similarity_rows(norm(n, references[n])) for n in names}
    JtJ = {n: np.einsum("vji,vjk->ik", refJ[n], refJ[n]) / len(references[n]) for n in names}
    jointJ = {(f, g): (similarity_rows(norm(f, pivots[(f, g)][0]))[0],
                       similarity_rows(norm(g, pivots[(f, g)][1]))[0]) for f, g in joints}

    # In each part's normalised coordinates (centred, unit RMS radius) the vertices'
    # mean squared residual is |q - q_meas|^2 (JtJ is the identity), and it splits
    # into the turn-and-scale part (a, b) and the position part (tx, ty).  Each gets
    # its own robust weight: a forearm gone astray along its elbow keeps its own turn
    # (only its position is overruled: it is moved back onto the elbow, not swung there
    # about its far end), a thigh shrunk and turned off the limb loses both, and its
    # hip and knee place it.
    def split(d):
        return float(np.hypot(d[0], d[1])), float(np.hypot(d[2], d[3]))

    def solve(t, weights):
        have = [n for n in names if np.isfinite(q_meas[n][t]).all()]
        free = [n for n in have if t not in key_frames[n]]
        index = {n: i for i, n in enumerate(free)}
        N = 4 * len(free)
        H = np.zeros((N, N))
        h = np.zeros(N)
        for n in free:
            i = 4 * index[n]
            # the measurement: the tracked polygon's vertices, whose squared residual
            # from a similarity q is (q - q_meas)^T JtJ (q - q_meas) per vertex
            W = np.diag(np.repeat(weights[n], 2)) @ JtJ[n]
            H[i:i + 4, i:i + 4] += W
            h[i:i + 4] += W @ q_meas[n][t]
        for pair in joints:
            f, g = pair
            if f not in have or g not in have:
                continue
            Jf, Jg = jointJ[pair]
            # JOINT_WEIGHT |Jf q_f - Jg q_g|^2 (px^2, like the measurements)
            for a, Ja, b, Jb in ((f, Jf, g, Jg), (g, Jg, f, Jf)):
                if a not in index:
                    continue
                sa = JOINT_WEIGHT
                i = 4 * index[a]
                H[i:i + 4, i:i + 4] += sa * Ja.T @ Ja
                if b in index:
                    j = 4 * index[b]
                    H[i:i + 4, j:j + 4] -= sa * Ja.T @ Jb
                else:
                    h[i:i + 4] += sa * Ja.T @ (Jb @ q_meas[b][t])
        out = {}
        if N:
            sol = np.linalg.lstsq(H, h, rcond=1e-12)[0]
            for n in free:
                q = sol[4 * index[n]: 4 * index[n] + 4]
                d = q - q_meas[n][t]
                out[n] = (q, split(d))
        return out

    # the residual scale from a plain (unweighted) solve of every frame
    plain = [solve(t, {n: (1.0, 1.0) for n in names}) for t in range(T)]
    res = [r for fr in plain for _, rr in fr.values() for r in rr]
    floor = 0.005 * float(np.median(list(size.values())))
    c = max(2.385 * 1.4826 * float(np.median(res)) if res else 0.0, floor)
    out = {n: polygons[n].copy() for n in names}
    weights = {n: np.ones(T) for n in names}
    for t in range(T):
        sol = plain[t]
        # graduated: the plain solve spreads one part's error over its neighbours, so
        # the Cauchy scale starts at the frame's largest residual and halves down to
        # c; weights from c at once would distrust every part of a bad frame alike
        ck = max([r for _, rr in sol.values() for r in rr] + [c])
        for _ in range(iterations):
            ck = max(0.5 * ck, c)
            w = {n: tuple(cauchy(r, ck) for r in sol[n][1]) if n in sol else (1.0, 1.0)
                 for n in names}
            sol = solve(t, w)
        for _ in range(3):
            w = {n: tuple(cauchy(r, c) for r in sol[n][1]) if n in sol else (1.0, 1.0)
                 for n in names}
            sol = solve(t, w)
        for n, (q, r) in sol.items():
            weights[n][t] = min(cauchy(x, c) for x in r)
            # the correction as a similarity applied to the tracked polygon (it keeps
            # an affine or perspective track's own shape)
            D = similarity_matrix(q) @ np.linalg.inv(similarity_matrix(q_meas[n][t]))
            out[n][t] = polygons[n][t] @ D[:2, :2].T + D[:2, 2]
    return out, weights


def articulate_tracks(polygons: dict, keys: dict, neighbours: dict, meeting_points: dict):
    """The whole post-pass: pivots, forest, consensus (module docstring).

    ``polygons[f]`` ``(T, V, 2)``; ``keys[f]`` ``{frame index: polygon}``;
    ``neighbours`` and ``meeting_points`` as tracking.feature_neighbours and
    tracking.feature_joints give them.  Returns ``(polygons, weights, joints)`` with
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
    sizes = {n: _size(references[n]) for n in names}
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
    joints = joint_tree(pivots, residuals, sizes, key_frames)
    in_refs = {}
    for f, g in joints:
        y, k, _ = pivots[(f, g)]
        yh = np.r_[y, 1.0]
        in_refs[(f, g)] = (np.linalg.solve(matrices[f][k], yh)[:2],
                           np.linalg.solve(matrices[g][k], yh)[:2])
    new, weights = articulated_consensus(polygons, references, key_frames, joints, in_refs)
    return new, weights, [(f, g) + pivots[(f, g)] for f, g in joints]
