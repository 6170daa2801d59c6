"""Second tracking pass constrained by the recovered doll (thesis 7.3; issue 19).

The first pass (``TrackFeatures``) follows every part on its own.  It is right most of
the time but fails with confidence where a part has little texture of its own (plain
black shorts turning about the hip drag the shins along; a thin forearm after its last
key).  The thesis's own remedy (7.3): fitting the doll "imposes physical constraints to
further refine the accuracy of tracked polygons".  ``RefineTracks`` does that as an
*articulated image alignment*: per frame, the pose vector of the doll (eq. 7.25, the
parametrisation of :mod:`nodegraph.nodes.pose`: root LCAT plus one relative angle per
joint) is fitted to the image directly, all parts jointly, so every part hangs from its
parent's joint and a part with weak evidence is carried by its neighbours.

The unknowns at frame ``t`` are TreeModel's internal pose ``q = [tx, ty, theta, s,
theta_1 ..]`` plus a *joint slack* ``delta_j`` (2 numbers per joint: the joint's shift
off where its parent puts it, carried by everything below it; :func:`slack_pose`).  A
doll recovered from a first pass on real motion is approximate (shoulders shrug, the
pelvis turns, its pivots wander 5-14 px RMS on the jumping jacks), so its joints are
held softly.  Each part ``p`` counts once when fully visible, whatever its pixel count::

    E = sum_p 1/N_p [ sum_i R_pi (I_t(y_pi) - g_p T_pi - c_p)^2 / var(T_p)           (texture)
                      + lambda_sil sum_j ((F_t(z_pj) - F_k(z_pj)) / 0.5)^2 ]       (silhouette)
        + sum_j |delta_j|^2 / (joint_slack * size_j)^2                             (slack)
        + hold * (pull towards the start, a small fraction of the mean curvature)

* ``T_pi``: luma of part ``p``'s texture at its key frame ``k`` (the last key met in the
  sweep's direction), sampled by ``tracking.build_template`` without the key's
  background-matching pixels and the pixels of nearer parts; ``y_pi`` where the doll
  puts them at ``t``; ``g_p, c_p`` the closed-form gain and bias; ``R_pi`` Tukey
  biweights (IRLS; their scale from the residuals decides only what is an outlier, the
  term is in units of the template's own contrast so its pull does not fade with the
  misfit); pixels covered by a nearer part at the current estimate have no vote; ``N_p``
  is the template's full weight, so a half-hidden part counts half.
* ``F``: the foreground, ``tracking.background_weight`` of a frame against the clean
  plate (given, or ``tracking.estimate_background`` from the first pass's polygons),
  blurred per pyramid level.  Every pixel of the key polygon, background ones included,
  must show at ``t`` the foreground value it showed at the key (``z_pj``): the outline
  of plain dark shorts or a thin forearm against the background pins the part where its
  interior texture says little, and a rough roto's background stays off the subject.
* Key texture points are carried into the doll's reference coordinates by the inverse
  of each part's transform at the doll's pose fitted to that key's shapes
  (:func:`fit_key_pose`), so at a key the doll gives back every key polygon exactly.

Minimisation: per frame, candidate starts (the first pass's pose from ``pose.fit_poses``,
the previous refined pose, its constant-velocity extrapolation), each first improved by
a swing search (:func:`swing_search`: each joint's angle turned by 10-30 degrees, parents
first, kept if it scores clearly better) then by Gauss-Newton with Levenberg damping and
the analytic Jacobian (``dy/dtheta_j = Jrot (y - W_j)`` on a part's path, as in
``TreeModel.jacobian``; ``dy/ddelta_j = I``) coarse to fine on ``tracking.luma_pyramid``;
the start whose result scores best (:func:`image_score`) wins.  Sweeps run forward and
backward over the plate; a frame where the whole tree is keyed restarts a sweep at the
keys' pose; ``tracking.blend_sweeps`` joins the two per part, so the result passes
exactly through every key polygon with no jump beside it.

Confidence of a part at a frame (:func:`part_score`): the aligned texture's normalised
correlation (clipped at 0) times its visible share (saturating at one half) times the
silhouette agreement.  A part is reported lost (NaN) only where less than ``min_visible``
of its texture is visible (hidden behind nearer parts, out of frame); elsewhere the doll
places it even where its own evidence is weak, and its confidence says so.

Measured (benchmarks/track_refine_real.py, jumping jacks, two keys; the first pass from
TrackFeatures on branch trackrefine): median / p90 / lost 13.0 / 66.3 px / 5% -> 10.9 /
34.7 px / 3%; issue 19's target (6 / 15 px) is not reached: the shorts (thighs) stay
15-16 px median, the shins and forearms 11-14.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import InputDataError
from ..graph.node import Input, Node, Output, Param
from ..graph.types import Frames, Image, Skeleton, Tracks
from .pose import TreeModel, _rot, fit_poses
from .tracking import (NearerMask, TrackResult, _radius, _sample, background_weight,
                       background_weight_of, blend_sweeps, build_template, downsample_mask,
                       level_weight_map, luma_pyramid, plate_background,
                       read_display_frames, weighted_zncc)

_JROT = np.array([[0.0, -1.0], [1.0, 0.0]])


# ----------------------------------------------------------------------------- geometry


def internal_pose(values: np.ndarray, labels, skeleton: Skeleton, tree) -> np.ndarray:
    """Pose vectors of ``tree`` (eq. 7.25 columns of ``labels``) as TreeModel's internal
    ``q = [tx, ty, theta, s, theta_1 ..]`` per frame (the translation in Cartesian form)."""
    col = {lab: i for i, lab in enumerate(labels)}
    r, phi = values[:, col[f"{tree.root}.r"]], values[:, col[f"{tree.root}.phi"]]
    cols = [r * np.cos(phi), r * np.sin(phi), values[:, col[f"{tree.root}.theta"]],
            values[:, col[f"{tree.root}.s"]]]
    cols += [values[:, col[f"{f}.theta"]] for f in skeleton.preorder(tree)[1:]]
    return np.stack(cols, 1)


def part_transform(model: TreeModel, q: np.ndarray, i: int):
    """``(A, b, W, Theta)``: part ``i`` maps a reference point ``x`` to ``A x + b`` at the
    pose ``q`` (without slack); ``W`` are the world pivots, ``Theta`` the absolute
    angles (TreeModel.world)."""
    _, Theta, W = model.world(np.asarray(q, np.float64)[:model.n_params])
    A = q[3] * _rot(Theta[i])
    return A, W[i] - A @ model.pivot[i], W, Theta


def slack_pose(model: TreeModel, q: np.ndarray) -> np.ndarray:
    """``q`` with a zero joint slack appended: two numbers per non-root part (the
    shift of its joint off where the parent puts it, see :func:`part_points_jacobian`)."""
    return np.concatenate([np.asarray(q, np.float64)[:model.n_params],
                           np.zeros(2 * (len(model.order) - 1))])


def part_points_jacobian(model: TreeModel, q: np.ndarray, i: int, x: np.ndarray):
    """World positions ``(N, 2)`` of reference points ``x`` of part ``i`` at pose ``q`` and
    their Jacobian ``(N, 2, len(q))`` (TreeModel's, for arbitrary points of a part).

    ``q`` may carry the joint slack after the pose (:func:`slack_pose`): joint ``j``'s
    world pivot ``W_j`` is shifted by ``delta_j``, and everything hanging from it with
    it.  A doll recovered from real motion is approximate (shoulders shrug, the pelvis
    turns, the pivots come from a first pass), so its joints are held softly: the
    slack costs ``|delta_j|^2 / (joint_slack * size)^2`` in :func:`refine_frame`."""
    n = len(model.order)
    _, Theta, W = model.world(q[:model.n_params])
    extended = len(q) > model.n_params
    if extended:
        delta = np.vstack([np.zeros((1, 2)), np.reshape(q[model.n_params:], (n - 1, 2))])
        W = W + model.anc @ delta
    A = q[3] * _rot(Theta[i])
    y = x @ A.T + (W[i] - A @ model.pivot[i])
    J = np.zeros((len(x), 2, len(q)))
    J[:, 0, 0] = 1.0
    J[:, 1, 1] = 1.0
    W0 = W[0]
    J[:, :, 3] = (y - W0) / q[3]
    for j in np.flatnonzero(model.anc[i]):
        col = 2 if j == 0 else 3 + j
        J[:, :, col] = (y - W[j]) @ _JROT.T
        if extended and j > 0:
            c = model.n_params + 2 * (j - 1)
            J[:, 0, c] = 1.0
            J[:, 1, c + 1] = 1.0
    return y, J


def fit_key_pose(model: TreeModel, polygons: dict, q0: np.ndarray, iterations: int = 20):
    """The pose that best fits the key polygons ``{feature: (V, 2)}`` of the tree's
    features (least squares on the vertices, Gauss-Newton from ``q0``, with the joint
    slack if ``q0`` has it)."""
    q = np.array(q0, np.float64)
    n = len(q)
    for _ in range(iterations):
        H = np.zeros((n, n))
        g = np.zeros(n)
        for i, f in enumerate(model.order):
            if polygons.get(f) is None:
                continue
            ref = model.reference[model.offsets[i]:model.offsets[i + 1]]
            y, J = part_points_jacobian(model, q, i, ref)
            r = (y - polygons[f]).reshape(-1)
            Jf = J.reshape(-1, n)
            H += Jf.T @ Jf
            g += Jf.T @ r
        dq = np.linalg.solve(H + 1e-6 * np.diag(np.diag(H)) + 1e-12 * np.eye(len(g)), g)
        q = q - dq
        if np.abs(dq).max() < 1e-9:
            break
    return q


# ----------------------------------------------------------------------------- frames


@dataclass
class FrameData:
    """What the objective reads of one frame: luma pyramid and its gradients, the
    foreground map blurred per level and its gradients (full-resolution coordinates
    divided by ``2^level``)."""

    luma: list
    grad: list
    fg: list
    fg_grad: list


def frame_data(display_rgb: np.ndarray, levels: int, foreground: np.ndarray | None) -> FrameData:
    pyr = luma_pyramid(display_rgb, levels)
    grads = [(cv2.Sobel(l, cv2.CV_32F, 1, 0, ksize=3, scale=1 / 8),
              cv2.Sobel(l, cv2.CV_32F, 0, 1, ksize=3, scale=1 / 8)) for l in pyr]
    fg, fgg = [], []
    if foreground is not None:
        for lev in range(len(pyr)):
            f = downsample_mask(foreground, lev)
            # blurred to about the level's own sampling so its gradient reaches a part
            # that is a few level pixels off its silhouette
            f = cv2.GaussianBlur(f, (0, 0), 1.5)
            fg.append(f)
            fgg.append((cv2.Sobel(f, cv2.CV_32F, 1, 0, ksize=3, scale=1 / 8),
                        cv2.Sobel(f, cv2.CV_32F, 0, 1, ksize=3, scale=1 / 8)))
    return FrameData(pyr, grads, fg, fgg)


# ----------------------------------------------------------------------------- templates


@dataclass
class PartTemplate:
    """A part's samples at one key frame and pyramid level, in the doll's reference
    coordinates: ``ref_points`` (N, 2), their ``values`` (luma for the texture,
    foreground for the silhouette) and ``weights``."""

    ref_points: np.ndarray
    values: np.ndarray
    weights: np.ndarray


def key_templates(fd: FrameData, polygons: dict, layers: dict, model: TreeModel,
                  key_pose: np.ndarray, bg_weight, levels: int, max_points: int,
                  occlusion_dilate: int):
    """Per part of ``model`` (present in ``polygons``, the key shapes of one key frame):
    ``(texture templates per level (None where the part is too thin), key polygon in
    reference coordinates, silhouette templates per level)``.  The key's
    background-matching pixels (``bg_weight(x0, y0, x1, y1)`` full-resolution crop, or
    None) and pixels of nearer parts do not count.

    Key-frame points are carried to a part's reference coordinates by the inverse of
    the part's transform at ``key_pose`` (the doll fitted to the key shapes): at that
    pose the doll gives back every key polygon exactly, whatever the roto's scale or
    the doll's pivots say about that key."""
    out = {}
    for f in model.order:
        if f not in polygons:
            continue
        P = polygons[f]
        near = [polygons[g] for g in polygons if g != f and layers[g] > layers[f]]
        nearer = NearerMask(near, occlusion_dilate) if near else None
        i = model.order.index(f)
        A, b, _, _ = part_transform(model, key_pose, i)
        Ainv = np.linalg.inv(A)
        to_ref = lambda p, Ainv=Ainv, b=b: (p - b) @ Ainv.T
        tpls, sils = [], []
        for lev in range(min(levels, len(fd.luma))):
            t = build_template(fd.luma[lev], P, lev, "similarity",
                               level_weight_map(lev, bg_weight, nearer), max_points)
            tpls.append(None if t is None else
                        PartTemplate(to_ref(t.points * 2 ** lev), t.values, t.weights))
            # the silhouette: every pixel of the key polygon (background-matching ones
            # too: a rough roto's background must stay off the subject) with its
            # foreground value at the key; only nearer parts' pixels are left out
            t = None
            if fd.fg:
                t = build_template(fd.fg[lev], P, lev, "similarity",
                                   level_weight_map(lev, None, nearer), max_points)
            sils.append(None if t is None else
                        PartTemplate(to_ref(t.points * 2 ** lev), t.values, t.weights))
        out[f] = (tpls, to_ref(P), sils)
    return out


# ----------------------------------------------------------------------------- objective


def _nearer_weights(points, polys_now: dict, layers: dict, f: str, dilate: int):
    """1 - (covered by a part nearer than ``f`` at its current polygon) at ``points``."""
    near = [p for g, p in polys_now.items() if g != f and layers[g] > layers[f]
            and p is not None and np.isfinite(p).all()]
    if not near or len(points) == 0:
        return np.ones(len(points))
    return 1.0 - NearerMask(near, dilate).at(points)


def part_scores(model, q, templates, fd: FrameData, polys_now, layers, dilate, level=0,
                parts=None):
    """Per part ``(zncc, visible share, silhouette agreement)`` at pose ``q``, at the
    finest level the part has a template at (``level`` or above); the agreement is one
    minus the mean difference of the frame's foreground from the key's over the part's
    key polygon (nearer parts' pixels left out)."""
    out = {}
    for i, f in enumerate(model.order):
        if f not in templates or (parts is not None and i not in parts):
            continue
        tpls = templates[f][0]
        lev = next((l for l in range(level, len(tpls)) if tpls[l] is not None), None)
        if lev is None:
            out[f] = (0.0, 0.0, 0.0)
            continue
        tp = tpls[lev]
        y, _ = part_points_jacobian(model, q, i, tp.ref_points)
        yl = y / 2 ** lev
        v = _sample(fd.luma[lev], yl)
        w = tp.weights * np.isfinite(v) * _nearer_weights(y, polys_now, layers, f, dilate)
        vis = float(w.sum() / max(tp.weights.sum(), 1e-12))
        z = weighted_zncc(tp.values, np.nan_to_num(v), w)
        fgs = 1.0
        sp = templates[f][2][lev] if len(templates[f]) > 2 else None
        if fd.fg and sp is not None:
            ys, _ = part_points_jacobian(model, q, i, sp.ref_points)
            fv = _sample(fd.fg[lev], ys / 2 ** lev)
            ws = sp.weights * np.isfinite(fv)
            ws = ws * _nearer_weights(ys, polys_now, layers, f, dilate)
            fgs = 1.0 - float((ws * np.abs(np.nan_to_num(fv) - sp.values)).sum()
                              / max(ws.sum(), 1e-12))
        out[f] = (z, vis, fgs)
    return out


def image_score(scores: dict) -> float:
    """One number to compare candidate poses of a frame: the mean over parts of
    :func:`part_score` (each part counts once)."""
    if not scores:
        return 0.0
    return float(np.mean([part_score(*v) for v in scores.values()]))


def part_score(z: float, vis: float, fgs: float) -> float:
    """A part's confidence from its :func:`part_scores` triple: the clipped correlation
    times the visible share (saturating at one half) times the silhouette agreement."""
    return float(np.clip(z, 0, 1) * min(1.0, vis / 0.5) * np.clip(fgs, 0, 1))


def swing_search(model: TreeModel, q: np.ndarray, templates: dict, fd: FrameData,
                 layers: dict, other_polys: dict, dilate: int, level: int,
                 swings_deg=(-30, -20, -10, 10, 20, 30), margin: float = 0.05) -> np.ndarray:
    """Each joint in turn (parents first), the relative angle among ``q``'s and
    ``q``'s turned by ``swings_deg`` that scores best (:func:`part_score`, mean over the
    parts hanging from the joint, at pyramid ``level``): a fast limb swings further in
    a frame than Gauss-Newton's basin reaches, and the doll makes the search one angle
    at a time instead of a part's four parameters.  A turn must beat the unturned
    angle by ``margin`` (a thin part with little texture scores nearly as well in many
    places; without evidence the angle stays put)."""
    q = np.array(q, np.float64)
    n = len(model.order)
    for j in range(1, n):
        sub = set(np.flatnonzero(model.anc[:, j]).tolist())
        if not any(model.order[i] in templates for i in sub):
            continue
        polys_now = dict(other_polys)
        for i, f in enumerate(model.order):
            if f in templates:
                polys_now[f] = part_points_jacobian(model, q, i, templates[f][1])[0]

        def sc(qq):
            r = part_scores(model, qq, templates, fd, polys_now, layers, dilate, level, sub)
            return np.mean([part_score(*v) for v in r.values()]) if r else 0.0
        best, best_s = q[3 + j], sc(q) + margin
        for d in np.radians(swings_deg):
            qq = q.copy()
            qq[3 + j] += d
            v = sc(qq)
            if v > best_s:
                best, best_s = qq[3 + j], v
        q[3 + j] = best
    return q


def refine_frame(model: TreeModel, q0: np.ndarray, templates: dict, fd: FrameData,
                 layers: dict, other_polys: dict, silhouette_weight: float, levels: int,
                 iterations: int, dilate: int, hold: float = 1e-3,
                 joint_slack: float = 0.25) -> np.ndarray:
    """Gauss-Newton (Levenberg-damped, IRLS with Tukey's biweight) on the objective of
    the module docstring, coarse to fine, from ``q0``.  ``other_polys`` are the current
    polygons of parts outside this tree (for occlusion); ``templates[f]`` is
    :func:`key_templates`' triple, optionally with a fourth item, a list of another
    key's ``(texture, silhouette)`` templates whose terms are added."""
    q = np.array(q0, np.float64)
    q_start = q.copy()
    n = len(q)
    sizes = np.array([max(_radius(templates[f][1]), 1.0) if f in templates else model.size
                      for f in model.order[1:]])
    for lev in range(min(levels, len(fd.luma)) - 1, -1, -1):
        polys_now = dict(other_polys)
        for i, f in enumerate(model.order):
            if f in templates:
                polys_now[f] = part_points_jacobian(model, q, i, templates[f][1])[0]
        occ, occ_sil = {}, {}
        for i, f in enumerate(model.order):
            if f not in templates:
                continue
            for store, tp in ((occ, templates[f][0][lev]), (occ_sil, templates[f][2][lev])):
                if tp is not None:
                    y, _ = part_points_jacobian(model, q, i, tp.ref_points)
                    store[f] = _nearer_weights(y, polys_now, layers, f, dilate)
        lam = 1e-3
        for it in range(iterations):
            H = np.zeros((n, n))
            g = np.zeros(n)
            for i, f in enumerate(model.order):
                if f not in templates:
                    continue
                # the part's own key's samples, then any other key's (both keys)
                sets = [(templates[f][0], templates[f][2], occ.get(f), occ_sil.get(f))]
                sets += [(tx, sx, None, None) for tx, sx in
                         (templates[f][3] if len(templates[f]) > 3 else [])]
                for tpl_l, sil_l, occ_t, occ_s in sets:
                    tp, sp = tpl_l[lev], sil_l[lev]
                    if tp is not None and occ_t is None:
                        y, _ = part_points_jacobian(model, q, i, tp.ref_points)
                        occ_t = _nearer_weights(y, polys_now, layers, f, dilate)
                    if sp is not None and occ_s is None:
                        y, _ = part_points_jacobian(model, q, i, sp.ref_points)
                        occ_s = _nearer_weights(y, polys_now, layers, f, dilate)
                    if tp is not None:
                        y, J = part_points_jacobian(model, q, i, tp.ref_points)
                        yl = y / 2 ** lev
                        v = _sample(fd.luma[lev], yl)
                        gx = _sample(fd.grad[lev][0], yl)
                        gy = _sample(fd.grad[lev][1], yl)
                        w = (tp.weights * np.isfinite(v) * np.isfinite(gx) * np.isfinite(gy)
                             * occ_t)
                        sw = w.sum()
                        if sw > 8:
                            v, gx, gy = np.nan_to_num(v), np.nan_to_num(gx), np.nan_to_num(gy)
                            tm, im = (w * tp.values).sum() / sw, (w * v).sum() / sw
                            vt = (w * (tp.values - tm) ** 2).sum()
                            gain = ((w * (tp.values - tm) * (v - im)).sum() / vt
                                    if vt > 1e-12 else 1.0)
                            gain = float(np.clip(gain, 0.3, 3.0))
                            r = v - (gain * (tp.values - tm) + im)
                            # Tukey's scale from the residuals decides only which pixels are
                            # outliers; the term itself is in units of the template's own
                            # contrast, a fixed scale (dividing by the adaptive scale would
                            # weaken a part's pull the further off it is)
                            sigma = max(1.2533 * (w * np.abs(r)).sum() / sw, 0.01)
                            u = r / (4.685 * sigma)
                            contrast = max(vt / sw, 1e-4)
                            # a part counts once when fully seen, and by the share of it
                            # seen when partly hidden (its few visible pixels say less)
                            rw = w * np.where(np.abs(u) < 1, (1 - u * u) ** 2, 0.0) / (
                                tp.weights.sum() * contrast)
                            Jr = np.einsum("nk,nkp->np", np.stack([gx, gy], -1) / 2 ** lev,
                                           J)
                            H += Jr.T @ (Jr * rw[:, None])
                            g += Jr.T @ (rw * r)
                    if sp is not None and fd.fg and silhouette_weight > 0:
                        y, J = part_points_jacobian(model, q, i, sp.ref_points)
                        yl = y / 2 ** lev
                        fv = _sample(fd.fg[lev], yl)
                        fx = _sample(fd.fg_grad[lev][0], yl)
                        fy = _sample(fd.fg_grad[lev][1], yl)
                        ws = sp.weights * np.isfinite(fv) * np.isfinite(fx) * np.isfinite(fy) * \
                            occ_s
                        sws = max(sp.weights.sum(), 1e-12)
                        rs = np.nan_to_num(fv) - sp.values
                        Js = np.einsum("nk,nkp->np",
                                       np.nan_to_num(np.stack([fx, fy], -1)) / 2 ** lev, J)
                        c = silhouette_weight * ws / (sws * 0.25)
                        H += Js.T @ (Js * c[:, None])
                        g += Js.T @ (c * rs)
            if not np.any(H):
                break
            # a pull towards the start, a small fraction of the typical curvature per
            # (pixel-scaled) parameter: it decides only what the image leaves free (a
            # part hidden behind nearer ones keeps its start's angle)
            D = np.concatenate([model.param_scale ** 2, np.ones(n - model.n_params)])
            ridge = hold * np.trace(H / D) / n * D
            H = H + np.diag(ridge)
            g = g + ridge * (q - q_start)
            if n > model.n_params:
                # the joints' slack, each joint's shift against its child's size
                c = np.repeat(1.0 / (max(joint_slack, 1e-6) * sizes) ** 2, 2)
                H[model.n_params:, model.n_params:] += np.diag(c)
                g[model.n_params:] += c * q[model.n_params:]
            dq = np.linalg.solve(H + lam * np.diag(np.diag(H)) + 1e-12 * np.eye(n), g)
            q = q - dq
            # converged: the largest vertex move of the step under a tenth of a level pixel
            move = np.abs(dq[:2]).max() + model.size * np.abs(dq[2:]).max()
            if move < 0.1 * 2 ** lev:
                break
    return q


# ----------------------------------------------------------------------------- sequence


def refine_tracks(frames_rgb, first: Tracks, skeleton: Skeleton, keys: dict,
                  background=None, levels: int = 3, max_points: int = 800,
                  silhouette_weight: float = 1.0,
                  iterations: int = 8, min_visible: float = 0.15, swing: bool = True,
                  joint_slack: float = 0.25, swing_level: int = 1, both_keys: bool = False,
                  occlusion_dilate: int = 2, progress=None) -> TrackResult:
    """RefineTracks' algorithm (module docstring) over a sequence.

    ``frames_rgb`` are display-referred ``(H, W, 3)`` frames (index 0..T-1, the frames
    of ``first``), ``first`` the first-pass tracks (with confidence), ``keys[f]`` a dict
    ``frame index -> (V, 2)`` of each feature's key polygons, ``background`` a
    display-referred clean plate or None (estimated from ``first``).  Features of
    ``first`` outside the skeleton are passed through.  ``swing_level`` is the pyramid
    level :func:`swing_search` scores at; ``both_keys`` adds the texture of the next key
    ahead to each part's own (measured on the jumping jacks: 10.9 / 35.6 px against
    10.6 / 32.6 px with the own key alone, so it is off by default).
    """
    T = len(frames_rgb)
    wrap = progress or (lambda it: it)
    H, W = frames_rgb[0].shape[:2]
    layers = {f: float(np.nanmedian(first.layers[f])) for f in first.polygons}
    conf_first = {f: np.nan_to_num(np.asarray(first.confidence.get(
        f, np.ones(T)), np.float64), nan=0.0) for f in first.polygons}
    background, tol, untrusted = plate_background(
        frames_rgb, lambda i: [p[i] for p in first.polygons.values()], background)
    fds = []
    for t in wrap(range(T)):
        fg = background_weight(frames_rgb[t], background, tol, untrusted)
        fds.append(frame_data(frames_rgb[t], levels, fg))

    bg_weight = background_weight_of(frames_rgb, background, tol, untrusted)

    poses = fit_poses(first, skeleton)
    out_polys = {f: np.array(first.polygons[f], np.float64) for f in first.polygons}
    out_conf = {f: conf_first[f].copy() for f in first.polygons}
    for tree in skeleton.trees:
        model = TreeModel(skeleton, tree)
        feats = model.order
        Qfirst = internal_pose(poses.values, poses.labels, skeleton, tree)
        # a frame where the whole tree is keyed restarts a sweep from the keys' pose
        tree_keys = sorted(set.intersection(*[set(keys[f]) for f in feats]))
        restart = tree_keys or sorted(set().union(*[set(keys[f]) for f in feats]))
        template_cache, key_poses = {}, {}
        swing_level = min(swing_level, levels - 1)

        def key_pose(k):
            # the doll fitted to the key shapes drawn at frame k (parts not keyed
            # there take the first pass's pose)
            if k not in key_poses:
                kp = {f: keys[f][k] for f in feats if k in keys[f]}
                key_poses[k] = fit_key_pose(model, kp, Qfirst[k])
            return key_poses[k]

        def templates_at(k, fs):
            if k not in template_cache:
                polys = {g: keys[g][k] for g in first.polygons if g in keys and k in keys[g]}
                lay = {g: layers[g] for g in polys}
                template_cache[k] = key_templates(fds[k], polys, lay, model, key_pose(k),
                                                  functools.partial(bg_weight, k),
                                                  levels, max_points,
                                                  occlusion_dilate)
            return {f: template_cache[k][f] for f in fs if f in template_cache[k]}

        def sweep(order):
            polys = {f: np.full_like(out_polys[f], np.nan) for f in feats}
            conf = {f: np.full(T, np.nan) for f in feats}
            q_prev = q_prev2 = None
            for t in wrap(order):
                # each part's texture: its last key met in this sweep's direction
                met = {f: [k for k in keys[f] if (k <= t if order[0] < order[-1] else k >= t)]
                       for f in feats}
                ref = {f: (max(m) if order[0] < order[-1] else min(m)) for f, m in met.items() if m}
                if not ref:
                    continue
                tpls = {}
                for f, k in ref.items():
                    tpls.update(templates_at(k, [f]))
                    ahead = [k2 for k2 in keys[f] if (k2 > t if order[0] < order[-1] else k2 < t)]
                    if both_keys and ahead and f in tpls:
                        # the key ahead too: its texture agrees with the part's look
                        # nearer it (thesis's tracking: both keys are references)
                        k2 = min(ahead) if order[0] < order[-1] else max(ahead)
                        other_key = templates_at(k2, [f]).get(f)
                        if other_key is not None:
                            tpls[f] = tpls[f][:3] + ([(other_key[0], other_key[2])],)
                if t in restart:
                    kpolys = {f: keys[f][t] for f in feats if t in keys[f]}
                    if len(kpolys) == len(feats):
                        q_prev, q_prev2 = slack_pose(model, key_pose(t)), None
                    for f, P in kpolys.items():
                        polys[f][t], conf[f][t] = P, 1.0
                    if len(kpolys) == len(feats):
                        continue
                other = {g: out_polys[g][t] for g in first.polygons if g not in feats}
                starts = [slack_pose(model, Qfirst[t])]
                if q_prev is not None:
                    starts.append(q_prev)
                    if q_prev2 is not None:
                        # constant velocity in pose space
                        starts.append(2 * q_prev - q_prev2)
                best, best_score = None, -np.inf
                for q0 in starts:
                    if swing:
                        q0 = swing_search(model, q0, tpls, fds[t], layers, other,
                                          occlusion_dilate, swing_level)
                    q = refine_frame(model, q0, tpls, fds[t], layers, other,
                                     silhouette_weight, levels, iterations,
                                     occlusion_dilate, joint_slack=joint_slack)
                    now = {**other, **{f: part_points_jacobian(model, q, i, tpls[f][1])[0]
                                       for i, f in enumerate(feats) if f in tpls}}
                    sc = part_scores(model, q, tpls, fds[t], now, layers, occlusion_dilate)
                    s = image_score(sc)
                    if s > best_score:
                        best, best_score, best_sc, best_now = q, s, sc, now
                q_prev, q_prev2 = best, q_prev
                for f in feats:
                    if f not in tpls or t in keys[f]:
                        if t in keys[f]:
                            polys[f][t], conf[f][t] = keys[f][t], 1.0
                        continue
                    z, vis, fgs = best_sc[f]
                    c = part_score(z, vis, fgs)
                    conf[f][t] = c
                    if vis >= min_visible:
                        polys[f][t] = best_now[f]
            return polys, conf

        fw = sweep(list(range(T)))
        bw = sweep(list(range(T - 1, -1, -1)))
        for f in feats:
            p, c = blend_sweeps((fw[0][f], fw[1][f]), (bw[0][f], bw[1][f]), set(keys[f]), T)
            out_polys[f], out_conf[f] = p, c
    return TrackResult(out_polys, out_conf)


def tracks_keys(tracks: Tracks, keys: Tracks | None) -> dict:
    """Each feature's key polygons ``{feature: {frame index: (V, 2)}}``: from ``keys``
    where given (frames of ``tracks`` where the key shape is finite), else the frames
    where the first pass's confidence is exactly 1 (how TrackFeatures marks its keys)."""
    index = {int(n): i for i, n in enumerate(tracks.frames)}
    out = {}
    for f, P in tracks.polygons.items():
        k = {}
        if keys is not None and f in keys.polygons:
            for row, n in enumerate(keys.frames):
                if int(n) in index and np.isfinite(keys.polygons[f][row]).all():
                    k[index[int(n)]] = np.array(keys.polygons[f][row], np.float64)
        elif f in tracks.confidence:
            c = np.asarray(tracks.confidence[f])
            for i in np.flatnonzero(c == 1.0):
                if np.isfinite(P[i]).all():
                    k[int(i)] = np.array(P[i], np.float64)
        out[f] = k
    return out


# ----------------------------------------------------------------------------- node


class RefineTracks(Node):
    """Refine tracks by fitting the doll to the image (thesis 7.3: the doll's physical
    constraints refine the tracked polygons).

    Per frame, the pose of the skeleton (eq. 7.25) is fitted jointly to every part's
    key-frame texture, warped by the doll's forward kinematics (background-matching and
    nearer-layer pixels left out), and to the foreground silhouette, from the first
    pass's pose and the neighbouring frame's; forward and backward sweeps from the keys
    are blended so the result passes exactly through every key.  Method: module
    docstring of nodegraph/nodes/track_refine.py.

    ``replace="lost"`` keeps the first pass wherever it reports a part and takes the
    doll's fit only for the part-frames it lost (:func:`fill_lost`): on the real shot
    the fit places the lost parts about as well as the tracked ones (a lost shin
    hangs from its knee), where refining every frame pulls the well-tracked arms off
    (docs/tracking.md, "A second pass with the doll").
    """

    version = 7
    inputs = (Input("plate", Frames, "the source plate"),
              Input("tracks", Tracks, "first-pass tracks (TrackFeatures), with confidence"),
              Input("skeleton", Skeleton, "the doll recovered from the first pass "
                    "(EstimatePivots -> RecoverStructure)"),
              Input("background", Image, "a clean plate (default: estimated from the "
                    "first-pass tracks)", optional=True),
              Input("keys", Tracks, "the key shapes (default: the first pass's frames "
                    "of confidence 1, TrackFeatures' keys)", optional=True))
    outputs = (Output("tracks", Tracks, "refined polygons at every plate frame with "
                      "per-frame confidence; NaN where the part is not visible"),)
    params = (
        Param("levels", "int", 3, "image pyramid levels of the fit (each halves the size)",
              min=1, max=8),
        Param("max_points", "int", 800, "template pixels sampled per part and level",
              min=50, max=200000),
        Param("silhouette_weight", "float", 1.0, "weight of the foreground term against "
              "the photometric one (0: texture only)", min=0.0),
        Param("iterations", "int", 8, "Gauss-Newton iterations per pyramid level",
              min=1, max=100),
        Param("joint_slack", "float", 0.25, "how far a joint may shift off where the "
              "doll puts it, in units of the child part's size (the doll from a first "
              "pass is approximate; 0 holds the joints rigid)", min=0.0),
        Param("swing", "bool", True, "search each joint's angle in 10-degree turns "
              "before the fit (fast limbs)"),
        Param("min_visible", "float", 0.15, "share of a part's template that must be "
              "visible (not hidden by nearer parts, inside the frame) for it to be "
              "reported", min=0.0, max=1.0),
        Param("occlusion_dilate", "int", 2, "pixels a nearer part's polygon grows by "
              "before its pixels are masked out", min=0, max=64),
        Param("replace", "str", "all", "all: every frame refined; lost: the first pass "
              "kept where it reports a part, the fit only where it lost one",
              choices=("all", "lost")),
    )

    def compute(self, ctx, plate, tracks, skeleton, background=None, keys=None):
        p = ctx.params
        missing = [f for f in skeleton.features if f not in tracks.polygons]
        if missing:
            raise ctx.error(f"the skeleton's features {', '.join(missing)} are not in the "
                            f"tracks (features: {', '.join(tracks.polygons) or 'none'})")
        for f in skeleton.features:
            nv, nt = len(skeleton.features[f].reference), tracks.polygons[f].shape[1]
            if nv != nt:
                raise ctx.error(f"feature {f!r} has {nt} vertices in the tracks but "
                                f"{nv} in the skeleton")
        if list(map(int, tracks.frames)) != list(map(int, plate.frame_numbers)):
            raise ctx.error(f"the tracks cover frames {tracks.frames[0]}-{tracks.frames[-1]}"
                            f", the plate {plate.frame_numbers[0]}-{plate.frame_numbers[-1]}")
        if tuple(tracks.image_size) != (plate.width, plate.height):
            raise ctx.error(f"the tracks are for a {tracks.image_size[0]}x"
                            f"{tracks.image_size[1]} image, the plate is "
                            f"{plate.width}x{plate.height}")
        k = tracks_keys(tracks, keys)
        nokey = [f for f in skeleton.features if not k[f]]
        if nokey:
            raise ctx.error(f"features {', '.join(nokey)} have no key frame (give the "
                            f"keys input, or tracks from TrackFeatures)")
        if p["replace"] == "lost" and all(reported(tracks, f).all()
                                          for f in skeleton.features):
            # nothing lost, nothing to fill: the first pass as it is, without the fit
            return {"tracks": tracks}
        frames, bg = read_display_frames(ctx, plate, background)
        try:
            res = refine_tracks(frames, tracks, skeleton, k, bg, levels=p["levels"],
                                max_points=p["max_points"],
                                silhouette_weight=p["silhouette_weight"],
                                iterations=p["iterations"], min_visible=p["min_visible"],
                                swing=p["swing"], joint_slack=p["joint_slack"],
                                occlusion_dilate=p["occlusion_dilate"],
                                progress=lambda it: ctx.progress(it, desc=ctx.node_id))
        except InputDataError as e:
            raise ctx.error(str(e)) from None
        polygons, confidence = res.polygons, res.confidence
        if p["replace"] == "lost":
            polygons, confidence = fill_lost(tracks, polygons, confidence)
        return {"tracks": Tracks(np.array(tracks.frames), tracks.image_size, polygons,
                                 {f: np.asarray(tracks.layers[f]) for f in polygons},
                                 confidence)}


def reported(tracks: Tracks, f: str) -> np.ndarray:
    """The frames (T,) bool where ``tracks`` reports feature ``f`` (a finite polygon)."""
    return np.isfinite(np.asarray(tracks.polygons[f], np.float64)).all(axis=(1, 2))


def fill_lost(first: Tracks, polygons: dict, confidence: dict) -> tuple[dict, dict]:
    """The first pass where it reports a part (a finite polygon), with its confidence
    (1 where it has none); ``polygons`` / ``confidence`` (the doll's fit) only at the
    part-frames it lost.  Returns new ``(polygons, confidence)`` dicts."""
    out_p, out_c = {}, {}
    for f, P in polygons.items():
        mine = np.asarray(first.polygons[f], np.float64)
        seen = reported(first, f)
        out_p[f] = np.where(seen[:, None, None], mine, np.asarray(P, np.float64))
        c = first.confidence.get(f) if first.confidence else None
        c = np.ones(len(mine)) if c is None else np.asarray(c, np.float64)
        out_c[f] = np.where(seen, c, np.asarray(confidence[f], np.float64))
    return out_p, out_c
