"""Camera motion: estimating the camera's image motion from the background, warping a
plate into the stabilised (reference) space and back, and moving tracks between them.

The thesis works "within the camera compensated sequence" (6.3.1): all the analysis and
editing of chapter 7 assumes a locked-off plate.  These nodes make any plate one: a
:class:`~nodegraph.graph.types.Camera` holds, per frame, the 3x3 homography ``H_t``
mapping a plate pixel position at frame ``t`` (continuous coordinates: pixel (i, j)
covers [i, i+1) x [j, j+1)) to the reference space, the reference frame's own being the
identity.  ``Stabilise`` resamples each frame through ``H_t`` (``invert``: through
``H_t^-1``), ``TransformTracks`` maps polygons the same way.

OpenCV puts pixel centres at integer coordinates, the project at +0.5: a project matrix
``M`` is ``T(-0.5) M T(+0.5)`` for cv2 (:func:`to_cv`, :func:`from_cv`).
"""

from __future__ import annotations

import math
import warnings

import cv2
import numpy as np

from ..errors import InputDataError, NodegraphError
from ..graph.framelist import format_frame_list
from ..graph.node import Input, Node, Output, Param
from ..graph.types import CAMERA_MODELS, Camera, Frames, Image, Tracks
from .raster import dilate_mask, fill_polygons
from .retexture import remap_points

# ============================================================================ matrices


def _translation(dx: float, dy: float) -> np.ndarray:
    return np.array([[1.0, 0.0, dx], [0.0, 1.0, dy], [0.0, 0.0, 1.0]])


def _scaling(s: float) -> np.ndarray:
    return np.diag([s, s, 1.0])


def to_cv(H: np.ndarray) -> np.ndarray:
    """A project matrix (pixel centres at +0.5) as cv2 wants it (centres at 0)."""
    return _translation(-0.5, -0.5) @ H @ _translation(0.5, 0.5)


def from_cv(M: np.ndarray) -> np.ndarray:
    """A cv2 matrix (pixel centres at 0) in project coordinates (centres at +0.5)."""
    M3 = np.vstack([M, [0.0, 0.0, 1.0]]) if M.shape == (2, 3) else M
    return _translation(0.5, 0.5) @ M3 @ _translation(-0.5, -0.5)


def apply_homography(H: np.ndarray, points) -> np.ndarray:
    """``points`` (..., 2) mapped by the 3x3 ``H`` (column vectors, homogeneous)."""
    p = np.asarray(points, dtype=np.float64)
    q = p @ H[:, :2].T + H[:, 2]
    return q[..., :2] / q[..., 2:3]


def image_corners(size) -> np.ndarray:
    """The four corners ``(4, 2)`` of a ``(width, height)`` image, continuous coords."""
    w, h = size
    return np.array([[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]])


def corner_error(H_est: np.ndarray, H_true: np.ndarray, size) -> float:
    """Mean distance (pixels) between the four image corners mapped by ``H_est`` and by
    ``H_true``: the accuracy measure of a registration (NaN if either is missing)."""
    if not (np.isfinite(H_est).all() and np.isfinite(H_true).all()):
        return float("nan")
    c = image_corners(size)
    return float(np.linalg.norm(apply_homography(H_est, c) - apply_homography(H_true, c),
                                axis=1).mean())


def fit_least_squares(src: np.ndarray, dst: np.ndarray, model: str) -> np.ndarray:
    """Least-squares 3x3 of ``model`` taking ``src`` (N, 2) onto ``dst`` (N, 2).

    Translation: mean offset.  Similarity: the complex-number Procrustes solution
    (Umeyama without reflection).  Affine: linear least squares.  Homography: the DLT
    on Hartley-normalised points."""
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    if model == "translation":
        d = (dst - src).mean(axis=0)
        return _translation(d[0], d[1])
    if model == "similarity":
        zs = src[:, 0] + 1j * src[:, 1]
        zd = dst[:, 0] + 1j * dst[:, 1]
        ms, md = zs.mean(), zd.mean()
        a = np.vdot(zs - ms, zd - md) / np.vdot(zs - ms, zs - ms).real
        b = md - a * ms
        return np.array([[a.real, -a.imag, b.real], [a.imag, a.real, b.imag], [0, 0, 1.0]])
    if model == "affine":
        A = np.hstack([src, np.ones((len(src), 1))])
        X, *_ = np.linalg.lstsq(A, dst, rcond=None)
        return np.vstack([X.T, [0.0, 0.0, 1.0]])
    H, _ = cv2.findHomography(src, dst, 0)
    return H


# ============================================================================ masks


def polygons_at(tracks: Tracks, frame: int) -> list[np.ndarray]:
    """The polygons of ``tracks`` at ``frame`` with their finite vertices, those with 3
    or more of them; none at a frame the tracks do not cover."""
    try:
        i = tracks.index_of(frame)
    except KeyError:
        return []
    out = []
    for name in tracks.features:
        p = tracks.polygons[name][i]
        p = p[np.isfinite(p).all(axis=1)]
        if len(p) >= 3:
            out.append(p)
    return out


def polygon_mask(polygons, shape: tuple[int, int], dilate: float) -> np.ndarray:
    """Bool ``(h, w)`` mask of ``polygons`` (:func:`polygons_at`) grown by ``dilate``
    pixels: the foreground that must not steer the camera estimate."""
    return dilate_mask(fill_polygons(polygons, shape), int(math.ceil(dilate))).astype(bool)


def analysis_gray(img: Image) -> np.ndarray:
    """Float32 ``(h, w)`` grey image the registration works on: Rec.709 luminance of the
    scene-linear colour, raised to 1/2.2 so that darks weigh as a viewer sees them."""
    px = img.pixels
    if "R" in px and "G" in px and "B" in px:
        y = (0.2126 * np.asarray(px["R"], np.float32) + 0.7152 * np.asarray(px["G"], np.float32)
             + 0.0722 * np.asarray(px["B"], np.float32))
    elif "Y" in px:
        y = np.asarray(px["Y"], np.float32)
    else:
        y = np.asarray(next(iter(px.values())), np.float32)
    y = np.nan_to_num(y, nan=0.0, posinf=0.0, neginf=0.0)
    return np.power(np.clip(y, 0.0, None), 1.0 / 2.2).astype(np.float32)


# ============================================================================ registration

#: fewest background features a robust fit accepts
MIN_FEATURES = 12


def footprint(H: np.ndarray, size) -> np.ndarray:
    """The corners ``(4, 2)`` of a ``size`` frame mapped by the cv2 matrix ``H`` (its
    outline in the key frame's or reference's space)."""
    return apply_homography(H, image_corners(size) - 0.5)


class _KeyFrame:
    """A frame others register against: its grey image, valid (background) mask,
    features, and its own plate -> reference matrix (cv2 coordinates)."""

    def __init__(self, gray: np.ndarray, valid: np.ndarray, H: np.ndarray,
                 max_features: int, index: int = 0):
        self.index = index                  # its frame's index in the sequence
        self.gray = gray
        self.valid = valid
        self.H = H
        h, w = gray.shape
        self.u8 = gray_u8(gray)
        self.points = detect_features(self.u8, valid, max_features)
        self.footprint = footprint(H, (w, h))


def gray_u8(gray: np.ndarray) -> np.ndarray:
    """An analysis grey image as the 8 bits cv2's corner detector and LK tracker take."""
    return np.clip(gray * 255.0, 0, 255).astype(np.uint8)


def detect_features(u8: np.ndarray, valid: np.ndarray, max_features: int) -> np.ndarray:
    """Shi-Tomasi corners ``(N, 2)`` (cv2 coordinates) on the valid background, spread
    over the frame by a minimum distance of 1/80 of its diagonal."""
    h, w = u8.shape
    m = valid.astype(np.uint8)
    pts = cv2.goodFeaturesToTrack(u8, maxCorners=max_features, qualityLevel=0.001,
                                  minDistance=max(3.0, math.hypot(w, h) / 80.0),
                                  mask=m, blockSize=7)
    return np.zeros((0, 2), np.float32) if pts is None else pts.reshape(-1, 2)


def robust_fit(src: np.ndarray, dst: np.ndarray, model: str,
               threshold: float) -> tuple[np.ndarray | None, np.ndarray]:
    """The ``model`` 3x3 taking ``src`` onto ``dst`` (N, 2) fitted robustly, and the
    inlier flags: MAGSAC++ (``cv2.USAC_MAGSAC``) for homographies, RANSAC for the
    affine family, a median-centred consensus for translation.  None if it fails."""
    if len(src) < MIN_FEATURES:
        return None, np.zeros(len(src), bool)
    if model == "homography":
        H, inl = cv2.findHomography(src, dst, cv2.USAC_MAGSAC, threshold,
                                    maxIters=2000, confidence=0.999)
    elif model in ("similarity", "affine"):
        fn = cv2.estimateAffinePartial2D if model == "similarity" else cv2.estimateAffine2D
        M, inl = fn(src, dst, method=cv2.RANSAC, ransacReprojThreshold=threshold,
                    maxIters=2000, confidence=0.999)
        H = None if M is None else np.vstack([M, [0.0, 0.0, 1.0]])
    else:
        d = dst - src
        inl = np.linalg.norm(d - np.median(d, axis=0), axis=1) < threshold
        H = fit_least_squares(src[inl], dst[inl], "translation") if inl.sum() else None
    if H is None or inl is None:
        return None, np.zeros(len(src), bool)
    inl = inl.ravel().astype(bool)
    if inl.sum() < MIN_FEATURES:
        return None, inl
    # the consensus set refitted by least squares (MAGSAC already weights its output)
    if model != "homography":
        H = fit_least_squares(src[inl], dst[inl], model)
    return H, inl


def match_features(key: _KeyFrame, u8: np.ndarray, valid: np.ndarray, T0: np.ndarray):
    """Key-frame features followed into a frame by pyramidal Lucas-Kanade, started at
    their positions predicted by ``T0`` (frame -> key, cv2 coordinates), kept when the
    backward track returns within 0.5 px and they land on the frame's background.
    Returns ``(points in the frame, points in the key)``."""
    if not len(key.points):
        return np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32)
    p_key = key.points.astype(np.float32)
    guess = apply_homography(np.linalg.inv(T0), p_key).astype(np.float32)
    lk = dict(winSize=(21, 21), maxLevel=3,
              criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01))
    # points as (N, 1, 2): cv2 5.1 mis-reads (N, 2) arrays here (measured: tracks
    # on two identical images moved by pixels)
    p_img, st, _ = cv2.calcOpticalFlowPyrLK(key.u8, u8, p_key.reshape(-1, 1, 2),
                                            guess.reshape(-1, 1, 2).copy(),
                                            flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk)
    back, st2, _ = cv2.calcOpticalFlowPyrLK(u8, key.u8, p_img, p_key.reshape(-1, 1, 2).copy(),
                                            flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk)
    p_img, back = p_img.reshape(-1, 2), back.reshape(-1, 2)
    ok = (st.ravel() == 1) & (st2.ravel() == 1) \
        & (np.linalg.norm(back - p_key, axis=1) < 0.5)
    h, w = u8.shape
    xi = np.clip(np.round(p_img[:, 0]).astype(int), 0, w - 1)
    yi = np.clip(np.round(p_img[:, 1]).astype(int), 0, h - 1)
    inside = (p_img[:, 0] >= 0) & (p_img[:, 0] <= w - 1) & (p_img[:, 1] >= 0) \
        & (p_img[:, 1] <= h - 1)
    ok &= inside
    ok[inside] &= valid[yi[inside], xi[inside]]
    return p_img[ok], p_key[ok]


def _warp_to_key(gray: np.ndarray, T: np.ndarray, shape) -> tuple[np.ndarray, np.ndarray]:
    """``gray`` resampled into the key frame through ``T`` (frame -> key, cv2), and
    where it has data."""
    h, w = shape
    warped = cv2.warpPerspective(gray, T, (w, h), flags=cv2.INTER_LINEAR,
                                 borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    cover = cv2.warpPerspective(np.ones_like(gray), T, (w, h), flags=cv2.INTER_NEAREST,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=0) > 0.5
    return warped, cover


def _params_of(W: np.ndarray, model: str) -> np.ndarray:
    """The parameter vector of a (normalised) key -> frame matrix ``W`` for ``model``."""
    if model == "translation":
        return np.array([W[0, 2], W[1, 2]])
    if model == "similarity":
        return np.array([W[0, 0], W[1, 0], W[0, 2], W[1, 2]])
    if model == "affine":
        return W[:2].ravel().copy()
    return (W / W[2, 2]).ravel()[:8].copy()


def _matrix_of(p: np.ndarray, model: str) -> np.ndarray:
    if model == "translation":
        return _translation(p[0], p[1])
    if model == "similarity":
        return np.array([[p[0], -p[1], p[2]], [p[1], p[0], p[3]], [0.0, 0.0, 1.0]])
    if model == "affine":
        return np.vstack([p.reshape(2, 3), [0.0, 0.0, 1.0]])
    return np.append(p, 1.0).reshape(3, 3)


def _jacobian(x, y, xw, yw, D, gx, gy, Iw, model: str) -> np.ndarray:
    """Rows d r / d (warp params, gain, offset) of ``r = a I(W x) + b - K(x)``, with
    ``gx, gy`` the gain-scaled image gradient at the warped points: ``(N, k + 2)``."""
    k = {"translation": 2, "similarity": 4, "affine": 6, "homography": 8}[model]
    J = np.empty((len(x), k + 2))
    if model == "translation":
        J[:, 0], J[:, 1] = gx, gy
    elif model == "similarity":
        J[:, 0] = gx * x + gy * y
        J[:, 1] = gy * x - gx * y
        J[:, 2], J[:, 3] = gx, gy
    elif model == "affine":
        J[:, 0], J[:, 1], J[:, 2] = gx * x, gx * y, gx
        J[:, 3], J[:, 4], J[:, 5] = gy * x, gy * y, gy
    else:
        gxd, gyd = gx / D, gy / D
        q = -(gxd * xw + gyd * yw)
        J[:, 0], J[:, 1], J[:, 2] = gxd * x, gxd * y, gxd
        J[:, 3], J[:, 4], J[:, 5] = gyd * x, gyd * y, gyd
        J[:, 6], J[:, 7] = q * x, q * y
    J[:, k] = Iw
    J[:, k + 1] = 1.0
    return J


def direct_align(key_gray: np.ndarray, key_valid: np.ndarray, gray: np.ndarray,
                 valid: np.ndarray, T: np.ndarray, model: str, robust: bool,
                 iterations: int = 40, max_points: int = 12000, tolerance: float = 1e-3):
    """Refine ``T`` (frame -> key, cv2 coordinates) by direct image alignment: Gauss-
    Newton on ``a * I(W x) + b - K(x)`` over the key frame's background pixels ``x``
    (``W = T^-1``, ``a``, ``b`` a gain and offset), Lucas & Kanade (1981) / Baker &
    Matthews (2004) forward-additive form.  With ``robust`` (no foreground given) the
    residuals are weighted by Tukey's biweight at 4.685 robust sigmas (iteratively
    reweighted least squares), so the moving subject drops out.  Returns ``(T, score)``
    with ``score`` the weighted correlation of the aligned background, or ``(None, 0)``.
    """
    h, w = key_gray.shape
    ys, xs = np.nonzero(key_valid)
    if len(xs) < 50:
        return None, 0.0
    if len(xs) > max_points:
        pick = np.linspace(0, len(xs) - 1, max_points).astype(np.int64)
        xs, ys = xs[pick], ys[pick]
    K = key_gray[ys, xs].astype(np.float64)
    gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3, scale=1.0 / 8.0)
    gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3, scale=1.0 / 8.0)
    stack = np.dstack([gray, gx, gy, valid.astype(np.float32)])
    # normalised coordinates keep the normal equations well conditioned
    s = 2.0 / max(w, h)
    N = np.array([[s, 0.0, -s * w / 2], [0.0, s, -s * h / 2], [0.0, 0.0, 1.0]])
    Ninv = np.linalg.inv(N)
    xn, yn = xs * s - s * w / 2, ys * s - s * h / 2
    Wn = N @ np.linalg.inv(T) @ Ninv
    p = _params_of(Wn / Wn[2, 2], model)
    a, b = 1.0, 0.0
    # the image corners (normalised), where each step is measured in pixels
    corners = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]) * (
        np.array([w, h]) * s / 2)
    for _ in range(iterations):
        Wn = _matrix_of(p, model)
        D = Wn[2, 0] * xn + Wn[2, 1] * yn + Wn[2, 2]
        xw_n = (Wn[0, 0] * xn + Wn[0, 1] * yn + Wn[0, 2]) / D
        yw_n = (Wn[1, 0] * xn + Wn[1, 1] * yn + Wn[1, 2]) / D
        xw, yw = (xw_n + s * w / 2) / s, (yw_n + s * h / 2) / s
        samp = remap_points(stack, xw, yw).astype(np.float64)
        ok = samp[:, 3] > 0.999
        if ok.sum() < 50:
            return None, 0.0
        Iw, Ix, Iy = samp[ok, 0], samp[ok, 1] / s, samp[ok, 2] / s
        r = a * Iw + b - K[ok]
        wts = np.ones_like(r)
        if robust:
            med = np.median(r)
            sigma = 1.4826 * np.median(np.abs(r - med)) + 1e-6
            u = (r - med) / (4.685 * sigma)
            wts = np.where(np.abs(u) < 1.0, (1.0 - u * u) ** 2, 0.0)
        J = _jacobian(xn[ok], yn[ok], xw_n[ok], yw_n[ok], D[ok], a * Ix, a * Iy, Iw, model)
        Jw = J * wts[:, None]
        A = Jw.T @ J
        g = Jw.T @ r
        try:
            dp = -np.linalg.solve(A + 1e-12 * np.eye(len(g)) * np.trace(A), g)
        except np.linalg.LinAlgError:
            return None, 0.0
        p = p + dp[:-2]
        a, b = a + dp[-2], b + dp[-1]
        W_new = _matrix_of(p, model)
        W_old = _matrix_of(p - dp[:-2], model)
        move = np.abs(apply_homography(W_new, corners) - apply_homography(W_old, corners)).max() / s
        if not np.isfinite(move):
            return None, 0.0
        if move < tolerance:
            break
    Kw = K[ok]
    sw = wts.sum()
    if sw <= 0:
        return None, 0.0
    mk, mi = (wts * Kw).sum() / sw, (wts * Iw).sum() / sw
    cov = (wts * (Kw - mk) * (Iw - mi)).sum()
    den = math.sqrt((wts * (Kw - mk) ** 2).sum() * (wts * (Iw - mi) ** 2).sum())
    score = cov / den if den > 0 else 0.0
    Wn = _matrix_of(p, model)
    W = Ninv @ Wn @ N
    if not np.isfinite(W).all() or abs(np.linalg.det(W)) < 1e-9:
        return None, 0.0
    T_out = np.linalg.inv(W)
    return T_out / T_out[2, 2], float(score)


def pyramid_align(key: "_KeyFrame", gray: np.ndarray, valid: np.ndarray, T: np.ndarray,
                  model: str, robust: bool):
    """:func:`direct_align` coarse to fine over a Gaussian pyramid (a basin of several
    pixels at the top level, full accuracy at the bottom)."""
    levels = 1
    while min(gray.shape) / 2 ** levels >= 60 and levels < 4:
        levels += 1
    kg, kv, ig, iv = [key.gray], [key.valid], [gray], [valid]
    for _ in range(levels - 1):
        kg.append(cv2.pyrDown(kg[-1]))
        ig.append(cv2.pyrDown(ig[-1]))
        kv.append(cv2.resize(kv[-1].astype(np.uint8), kg[-1].shape[::-1],
                             interpolation=cv2.INTER_NEAREST) > 0)
        iv.append(cv2.resize(iv[-1].astype(np.uint8), ig[-1].shape[::-1],
                             interpolation=cv2.INTER_NEAREST) > 0)
    for lev in range(levels - 1, -1, -1):
        f = 2.0 ** lev
        # cv2 coordinates at a level: x_l = (x + 0.5) / f - 0.5
        L = to_cv(_scaling(1.0 / f))
        Tl = L @ T @ np.linalg.inv(L)
        Tl, score = direct_align(kg[lev], kv[lev], ig[lev], iv[lev], Tl, model, robust,
                                 iterations=12 if lev else 15,
                                 tolerance=0.01 if lev else 0.002)
        if Tl is None:
            return None, 0.0
        T = np.linalg.inv(L) @ Tl @ L
        T = T / T[2, 2]
    return T, score


def _overlap(footprint_a: np.ndarray, footprint_b: np.ndarray) -> float:
    """Area of the intersection of two quadrilaterals over the first one's area."""
    from shapely.geometry import Polygon
    pa, pb = Polygon(footprint_a), Polygon(footprint_b)
    if not (pa.is_valid and pb.is_valid) or pa.area <= 0:
        return 0.0
    return float(pa.intersection(pb).area / pa.area)


def register_frame(key: _KeyFrame, gray: np.ndarray, valid: np.ndarray, T0: np.ndarray,
                   model: str, robust: bool, min_correlation: float,
                   refine_only: bool = False):
    """Register one frame against a key frame: ``(T, score)``, ``T`` frame -> key (cv2)
    or None.

    Features followed from the key frame and a robust fit give a second starting point
    besides ``T0`` (the neighbouring frame's registration); the one whose background
    agrees better starts direct alignment (:func:`pyramid_align`), which brings it to a
    small fraction of a pixel.  A result whose background correlation is below
    ``min_correlation``, or that moves the frame's corners far from where it started, is
    refused: never a wild matrix.  ``refine_only`` (``T0`` is already close: a second
    pass) skips the features and the coarse pyramid levels."""
    h, w = gray.shape
    if refine_only:
        T2, score = direct_align(key.gray, key.valid, gray, valid, T0, model, robust,
                                 iterations=15, tolerance=0.002)
        if T2 is None or score < min_correlation:
            return None, score
        return T2, score
    p_img, p_key = match_features(key, gray_u8(gray), valid, T0)
    thr = max(1.0, math.hypot(w, h) / 1000.0)
    T_feat, _ = robust_fit(p_img, p_key, model, thr)
    T1 = T0
    if T_feat is not None:
        costs = [_background_cost(key, gray, valid, T) for T in (T0, T_feat)]
        T1 = (T0, T_feat)[int(np.argmin(costs))]
    T2, score = pyramid_align(key, gray, valid, T1, model, robust)
    if T2 is None:
        return None, 0.0
    c = image_corners((w, h)) - 0.5
    jump = np.linalg.norm(apply_homography(T2, c) - apply_homography(T1, c), axis=1).max()
    if score < min_correlation or jump > 0.1 * math.hypot(w, h):
        return None, score
    return T2, score


def _background_cost(key: _KeyFrame, gray: np.ndarray, valid: np.ndarray, T) -> float:
    """Median absolute difference of the key frame's background and the frame aligned by
    ``T`` (at the analysis resolution): which of two starting points is nearer the truth."""
    warped, cover = _warp_to_key(gray, T, key.gray.shape)
    use = cover & key.valid
    if use.sum() < 50:
        return float("inf")
    return float(np.median(np.abs(warped[use] - key.gray[use])))


def estimate_camera(images, foreground=None, model: str = "homography",
                    reference_index: int = 0,
                    min_correlation: float = 0.8, max_features: int = 800,
                    analysis_width: int = 1024, on_frame=None) -> tuple[np.ndarray, list]:
    """The camera's image motion of a sequence: per frame the plate -> reference 3x3
    (project coordinates), NaN where a frame cannot be registered.

    ``images`` is a sequence of float32 grey frames ``(h, w)`` (EstimateCamera reads
    its plate lazily through :func:`_estimate`), ``foreground`` None or a callable
    ``i -> bool (h, w)`` mask of pixels that must not steer the estimate (the subject),
    or None for a frame whose subject is not known (key shapes drawn at a few frames).
    Frames are registered outward from ``reference_index``, each one directly against
    a key frame (the reference, or, once the camera has moved away from it, a later key
    frame overlapping it most), never through a chain of frame-to-frame steps, so no
    drift accumulates and a pan that returns comes back to the same matrices.  Each
    registration is background features followed by pyramidal Lucas-Kanade (Bouguet
    2000) and a robust fit (MAGSAC++, Barath et al. 2020), then direct alignment
    (:func:`direct_align`, Gauss-Newton over the background pixels; Tukey-weighted
    unless the foreground is masked out of both frames, so what moves against the
    camera drops out).  A second
    pass restricts the reference's background to what holds still in the stabilised
    space (:func:`stable_background`) and refines every frame from its first-pass
    matrix.  Frames wider than ``analysis_width`` are analysed at half (quarter...)
    resolution.  Returns ``(homographies (n, 3, 3), correlations)``.
    """
    if callable(images):
        raise ValueError("estimate_camera: pass a sequence of frames, not a callable")
    return _estimate(lambda i: images[i], len(images), foreground, model, reference_index,
                     min_correlation, max_features, analysis_width, on_frame)


def analysis_factor(width: int, analysis_width: int) -> int:
    """The power of two a ``width``-wide plate is reduced by for registration: the
    smallest that brings it to ``analysis_width`` or less."""
    factor = 1
    while width / factor > analysis_width:
        factor *= 2
    return factor


def _estimate(get, n: int, foreground, model: str, ref: int,
              min_correlation: float, max_features: int, analysis_width: int, on_frame):
    if model not in CAMERA_MODELS:
        raise ValueError(f"unknown camera model {model!r}")
    first = get(ref)
    full_h, full_w = first.shape
    factor = analysis_factor(full_w, analysis_width)

    masked = set()               # frames whose foreground is known (masked out)

    def prepare(i, gray):
        if factor > 1:
            gray = cv2.resize(gray, (full_w // factor, full_h // factor),
                              interpolation=cv2.INTER_AREA)
        h, w = gray.shape
        valid = np.ones((h, w), bool)
        if foreground is not None:
            fg = foreground(i)
            if fg is not None:
                if factor > 1:
                    fg = cv2.resize(fg.astype(np.uint8), (w, h),
                                    interpolation=cv2.INTER_NEAREST) > 0
                valid &= ~fg
                masked.add(i)
        return gray, valid

    def robust(i, key_index):
        # robust weights unless the subject is masked out of both frames: a sparse
        # foreground (key shapes at a few frames) leaves the subject in the others,
        # where a plain fit follows it (the walker with its one key: 55 of 100
        # frames not registered)
        return not (i in masked and key_index in masked)

    g0, v0 = prepare(ref, first)
    # (a first pass stopping at half resolution halves its cost, but measured on the
    # real plate the refinement then ends 0.30 px from the identity instead of 0.25)
    Hcv, rho = _register_sequence(get, prepare, n, ref, g0, v0, model, robust,
                                  min_correlation, max_features, None, on_frame)
    # second pass: the reference's background restricted to what holds still in the
    # stabilised space (foliage, water, flares and a subject that stays put are not the
    # camera), every frame registered again from its first-pass matrix
    for _ in range(REFINE_PASSES):
        stable = stable_background(get, prepare, Hcv, ref, g0, v0)
        v_ref = v0 if stable is None else v0 & stable
        Hcv, rho = _register_sequence(get, prepare, n, ref, g0, v_ref, model, robust,
                                      min_correlation, max_features, Hcv, None)
    S, Sinv = _scaling(factor), _scaling(1.0 / factor)
    H = np.full((n, 3, 3), np.nan)
    for i, Hi in Hcv.items():
        Hp = S @ from_cv(Hi) @ Sinv
        H[i] = Hp / Hp[2, 2]
    H[ref] = np.eye(3)
    rho[ref] = 1.0
    return H, rho


def _register_sequence(get, prepare, n, ref, g0, v0, model, robust, min_correlation,
                       max_features, initial, on_frame):
    """One registration pass over the sequence outward from ``ref`` (cv2 matrices by
    frame index, and correlations); ``initial`` (a previous pass) seeds each frame;
    ``robust(i, key_index)`` whether frame ``i``'s registration against the key frame
    at ``key_index`` needs robust weights."""
    h, w = g0.shape
    rho = [float("nan")] * n
    rho[ref] = 1.0
    keys = [_KeyFrame(g0, v0, np.eye(3), max_features, ref)]
    Hcv = {ref: np.eye(3)}
    order = list(range(ref + 1, n)) + list(range(ref - 1, -1, -1))
    for i in order:
        if initial is not None and i in initial:
            H0 = initial[i]
        else:
            # the nearest registered frame towards the reference predicts this one
            j = i - 1 if i > ref else i + 1
            while j not in Hcv and j != ref:
                j = j - 1 if i > ref else j + 1
            H0 = Hcv.get(j, np.eye(3))
        gray, valid = prepare(i, get(i))
        foot = footprint(H0, (w, h))
        overlaps = [_overlap(foot, k.footprint) for k in keys]
        # the earliest key frame overlapping well (the reference first), else the best
        good = [k for k, o in zip(keys, overlaps) if o >= 0.5]
        key = good[0] if good else keys[int(np.argmax(overlaps))]
        T0 = np.linalg.inv(key.H) @ H0
        T, r = register_frame(key, gray, valid, T0 / T0[2, 2], model,
                              robust(i, key.index), min_correlation,
                              refine_only=initial is not None and i in initial)
        if T is not None:
            Hi = key.H @ T
            Hi = Hi / Hi[2, 2]
            Hcv[i] = Hi
            rho[i] = r
            foot = footprint(Hi, (w, h))
            if max(_overlap(foot, k.footprint) for k in keys) < 0.7:
                keys.append(_KeyFrame(gray, valid, Hi, max_features, i))
        if on_frame is not None:
            on_frame(i)
    return Hcv, rho


#: refinement passes after the first (each: stable background, then every frame again)
REFINE_PASSES = 1

#: frames sampled for the stable-background test
STABLE_SAMPLES = 16


def stable_background(get, prepare, Hcv: dict, ref: int, g0: np.ndarray,
                      v0: np.ndarray) -> np.ndarray | None:
    """Bool mask of the reference frame's pixels that hold still in the stabilised space.

    Up to :data:`STABLE_SAMPLES` registered frames, evenly spread, are aligned to the
    reference by their first-pass matrices; a pixel whose median absolute difference
    over them exceeds 3 times that median's median over the image (and 2 grey levels in
    a thousand) moves on its own: foliage, water, reflections, or a subject that keeps
    its place.  The mask is eroded by 2 pixels into the moving areas' borders.  None
    when there are too few frames to tell, or when less than a fifth would remain.
    """
    others = sorted(i for i in Hcv if i != ref)
    if len(others) < 4:
        return None
    pick = [others[int(k)] for k in np.linspace(0, len(others) - 1,
                                               min(STABLE_SAMPLES, len(others)))]
    h, w = g0.shape
    diffs = []
    for i in pick:
        gray, _ = prepare(i, get(i))
        warped, cover = _warp_to_key(gray, Hcv[i], (h, w))
        d = np.abs(warped - g0)
        d[~cover] = np.nan
        diffs.append(d)
    with warnings.catch_warnings():       # pixels no sampled frame covers: NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        med = np.nanmedian(np.stack(diffs), axis=0)
    known = np.isfinite(med) & v0
    if known.sum() < 100:
        return None
    level = max(3.0 * float(np.median(med[known])), 2e-3)
    moving = (np.nan_to_num(med, nan=0.0) > level).astype(np.uint8)
    moving = cv2.dilate(moving, np.ones((5, 5), np.uint8))
    stable = moving == 0
    if (stable & v0).sum() < 0.2 * v0.sum():
        return None
    return stable


# ============================================================================ warping


def warped_window(H: np.ndarray, size) -> tuple[int, int, int, int]:
    """The integer window ``(x, y, w, h)`` (project coordinates) holding the image of a
    ``size`` frame mapped by ``H``: the overscan a stabilised frame needs."""
    c = apply_homography(H, image_corners(size))
    x0, y0 = np.floor(c.min(axis=0) + 1e-6)
    x1, y1 = np.ceil(c.max(axis=0) - 1e-6)
    return int(x0), int(y0), int(x1 - x0), int(y1 - y0)


def warp_image(img: Image, H: np.ndarray, src_origin, out_window) -> dict:
    """The channels of ``img`` resampled through ``H`` (source -> output, project
    coordinates) into ``out_window`` ``(x, y, w, h)``, by name.

    ``src_origin`` is where the source pixels start (project coordinates: its data
    window's corner relative to the display window).  Every channel is resampled with
    OpenCV's Lanczos filter (``cv2.INTER_LANCZOS4``, an 8x8 windowed sinc) except uint
    channels (ids), which take the nearest sample; outside the source is 0 (alpha 0).
    """
    ox, oy, ow, oh = out_window
    M = _translation(-ox, -oy) @ H @ _translation(src_origin[0], src_origin[1])
    Mcv = to_cv(M / M[2, 2])
    out = {}
    for name, a in img.pixels.items():
        a = np.asarray(a)
        if a.dtype == np.uint32:
            res = cv2.warpPerspective(a.view(np.float32), Mcv, (ow, oh),
                                      flags=cv2.INTER_NEAREST,
                                      borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            res = res.view(np.uint32)
        else:
            src = a.astype(np.float32, copy=False)
            res = cv2.warpPerspective(src, Mcv, (ow, oh), flags=cv2.INTER_LANCZOS4,
                                      borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            res = res.astype(a.dtype, copy=False)
        res = np.ascontiguousarray(res)
        res.setflags(write=False)
        out[name] = res
    return out


class _StabiliseFrame:
    """The per-frame function of Stabilise's output (a plain class, so it pickles)."""

    def __init__(self, frames: Frames, camera: Camera, invert: bool, node: str,
                 fill: Frames | None = None):
        self.frames = frames
        self.camera = camera
        self.invert = invert
        self.node = node
        self.fill = fill

    def __call__(self, n: int) -> Image:
        src = self.frames.frame(n, overscan=True)
        H = self.camera.matrix(n)
        dx, dy, dw, dh = self.frames.display_window
        if H is None:
            if self.invert:
                raise NodegraphError(
                    f"node '{self.node}' (Stabilise): frame {n} was not registered by the "
                    "camera (null), so it cannot be put back into the plate's camera")
            # a frame the camera could not place: transparent in the reference space
            return Image({c: np.zeros((dh, dw), a.dtype) for c, a in src.pixels.items()},
                         src.metadata)
        sw = src.data_window
        origin = (0, 0) if sw is None else (sw[0] - dx, sw[1] - dy)
        if self.invert:
            M = np.linalg.inv(H)
            window = (0, 0, dw, dh)
        else:
            M = H
            window = warped_window(H, (dw, dh))
        px = warp_image(src, M, origin, window)
        if self.invert and self.fill is not None:
            px = fill_uncovered(px, self.fill.frame(n), src, M, origin, window)
        data = (window[0] + dx, window[1] + dy, window[2], window[3])
        return Image(px, src.metadata,
                     data_window=None if data == tuple(self.frames.display_window) else data)


def fill_uncovered(px: dict, fill: Image, src: Image, M: np.ndarray, origin,
                   window) -> dict:
    """``px`` (warped channels) completed by ``fill``'s where the warped source had no
    data: ``px + (1 - coverage) * fill``, the coverage being the source's data window
    warped the same way (bilinear, so the seam is a pixel wide).  Channels ``fill``
    lacks, and uint channels, are left as they are."""
    ones = np.ones(np.shape(next(iter(src.pixels.values())))[:2], np.float32)
    ox, oy, ow, oh = window
    Mw = to_cv(_translation(-ox, -oy) @ M @ _translation(origin[0], origin[1]))
    cover = cv2.warpPerspective(ones, Mw / Mw[2, 2], (ow, oh),
                                flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                                borderValue=0)
    gap = 1.0 - np.clip(cover, 0.0, 1.0)
    if not gap.any():
        return px
    out = dict(px)
    for name, a in px.items():
        if name not in fill.pixels or a.dtype == np.uint32:
            continue
        f = np.asarray(fill.pixels[name], np.float32)
        res = (np.asarray(a, np.float32) + gap * f).astype(a.dtype)
        res.setflags(write=False)
        out[name] = res
    return out


def stabilise(frames: Frames, camera: Camera, invert: bool = False,
              node: str = "stabilise", fill: Frames | None = None) -> Frames:
    """``frames`` warped into the camera's reference space (``invert``: back from it),
    lazily, frame by frame.  Forward, each frame's data window grows to hold every
    source pixel (overscan); inverted, the output is the display window, and where the
    frames reach no further than their display window (an edit that kept no overscan)
    ``fill`` (the original plate) gives the pixels they do not cover."""
    have = set(camera.frames.tolist())
    missing = [int(f) for f in frames.frame_numbers if f not in have]
    if missing:
        raise InputDataError(
            f"node '{node}' (Stabilise): the camera has no frame {missing[0]} (camera "
            f"frames {format_frame_list(camera.frames.tolist())}, plate frames "
            f"{format_frame_list(list(frames.frame_numbers))})")
    if tuple(camera.image_size) != (frames.width, frames.height):
        raise InputDataError(
            f"node '{node}' (Stabilise): the camera is for {camera.image_size[0]}x"
            f"{camera.image_size[1]} frames, the plate is {frames.width}x{frames.height}")
    if fill is not None:
        if not invert:
            raise InputDataError(f"node '{node}' (Stabilise): the fill input is used "
                                 "with invert=true only")
        if (fill.width, fill.height) != (frames.width, frames.height):
            raise InputDataError(f"node '{node}' (Stabilise): fill is {fill.width}x"
                                 f"{fill.height}, the frames {frames.width}x{frames.height}")
        absent = [f for f in frames.frame_numbers if f not in fill]
        if absent:
            raise InputDataError(f"node '{node}' (Stabilise): fill has no frame {absent[0]}")
    return frames.derive(_StabiliseFrame(frames, camera, invert, node, fill))


# ============================================================================ tracks


def transform_tracks(tracks: Tracks, camera: Camera, invert: bool = False) -> tuple[Tracks, list]:
    """``tracks`` mapped into the reference space by each frame's homography (``invert``:
    from it back to the plate).  Frames the camera did not register lose their polygons
    (NaN); they are returned as the second value."""
    lost = []
    polys = {name: np.array(tracks.polygons[name], copy=True) for name in tracks.features}
    for i, f in enumerate(tracks.frames):
        H = camera.matrix(int(f))
        if H is None:
            lost.append(int(f))
            for name in polys:
                polys[name][i] = np.nan
            continue
        M = np.linalg.inv(H) if invert else H
        for name in polys:
            polys[name][i] = apply_homography(M, polys[name][i])
    return tracks.replace(polygons=polys), lost


# ============================================================================ nodes


class EstimateCamera(Node):
    """Estimate the camera's image motion from the plate's background: per frame the
    homography to the reference frame's space (or a simpler model), null where a frame
    cannot be registered (with one warning naming them).

    Each frame is registered directly against a key frame (the reference while it
    overlaps), so nothing drifts: background corners followed by pyramidal
    Lucas-Kanade and a robust fit (MAGSAC++ / RANSAC) start a direct (Gauss-Newton)
    alignment of the background, then a second pass refines every frame against the
    part of the reference that holds still in the stabilised space.  The subject is
    kept out by ``tracks`` (polygons grown by ``dilate``), by a ``mask`` matte, or, with
    neither, by robust (Tukey) weights; in a frame where the tracks have no polygon (key
    shapes drawn at a few frames, before anything is tracked) by the robust weights
    too.
    """

    version = 2
    inputs = (Input("plate", Frames, "the plate whose camera moves"),
              Input("tracks", Tracks, "optional tracked polygons of the subject: excluded as "
                    "foreground", optional=True),
              Input("mask", Frames, "optional matte of the foreground to exclude (its "
                    "mask_channel > 0.5)", optional=True))
    outputs = (Output("camera", Camera, "per frame the plate -> reference homography"),)
    params = (
        Param("model", "str", "homography", "motion model of the camera's image",
              choices=CAMERA_MODELS),
        Param("reference", "int", None, "reference frame, whose space the others map to "
              "(default: the first frame)"),
        Param("dilate", "float", 8.0, "pixels the foreground (tracks or mask) grows by "
              "before it is excluded", min=0.0),
        Param("mask_channel", "str", "A", "channel of the mask input holding the matte"),
        Param("min_correlation", "float", 0.8, "a frame whose background correlates less "
              "with its key frame after alignment is not registered", min=0.0, max=1.0),
        Param("analysis_width", "int", 1024, "frames wider than this are analysed at "
              "half (quarter...) resolution, for speed", min=64),
    )

    def compute(self, ctx, plate, tracks=None, mask=None):
        p = ctx.params
        frames = list(plate.frame_numbers)
        if not frames:
            raise ctx.error("the plate has no frames")
        ref = frames[0] if p.get("reference") is None else int(p["reference"])
        if ref not in plate:
            raise ctx.error(f"reference frame {ref} is not in the plate (frames "
                            f"{format_frame_list(frames)})")
        if plate.pixel_aspect != 1.0:
            raise ctx.error(f"pixel aspect {plate.pixel_aspect} is not supported (square "
                            "pixels only)")
        w, h = plate.width, plate.height
        chan = p["mask_channel"]
        if mask is not None:
            if chan not in mask.channel_names:
                raise ctx.error(f"mask_channel {chan!r} is not a channel of the mask "
                                f"(it has {', '.join(mask.channel_names)})")
            absent = [f for f in frames if f not in mask]
            if absent:
                raise ctx.error(f"the mask has no frame {absent[0]}")

        def foreground(i):
            # None where nothing says where the subject is: the tracks have no polygon
            # at the frame (key shapes are drawn at a few frames only) and no mask
            f = frames[i]
            fg = np.zeros((h, w), bool)
            known = False
            drawn = polygons_at(tracks, f) if tracks is not None else []
            if drawn:
                fg |= polygon_mask(drawn, (h, w), p["dilate"])
                known = True
            if mask is not None:
                m = np.asarray(mask.frame(f).pixels[chan], np.float32) > 0.5
                fg |= dilate_mask(m, int(math.ceil(p["dilate"]))) > 0
                known = True
            return fg if known else None

        use_fg = tracks is not None or mask is not None
        H, _ = _estimate(lambda i: analysis_gray(plate.frame(frames[i])), len(frames),
                         foreground if use_fg else None, p["model"], frames.index(ref),
                         p["min_correlation"], 800, p["analysis_width"], None)
        bad = [f for f, Hi in zip(frames, H) if not np.isfinite(Hi).all()]
        if bad:
            ctx.warn(f"{len(bad)} frame(s) could not be registered (null in the camera): "
                     f"{format_frame_list(bad)}")
        return {"camera": Camera(frames=frames, reference=ref, model=p["model"],
                                 image_size=(w, h), homographies=H)}


class Stabilise(Node):
    """Warp each frame into the camera's reference (stabilised) space, or with ``invert``
    back into the plate's moving camera.

    Forward, every source pixel is kept: each frame's EXR data window grows past the
    display window as far as the warped frame reaches (overscan), so Stabilise then
    Stabilise invert gives back the plate in its display window.  Resampling: OpenCV's
    Lanczos filter (``cv2.INTER_LANCZOS4``); uint channels take the nearest sample.
    A frame the camera did not register is transparent forward and an error inverted.
    """

    version = 1
    inputs = (Input("frames", Frames, "the plate (or, with invert, frames in the reference "
                    "space)"),
              Input("camera", Camera, "the camera's image motion, covering every frame"),
              Input("fill", Frames, "optional, with invert: the original plate, whose "
                    "pixels fill what the frames do not cover (an edit without overscan)",
                    optional=True))
    outputs = (Output("frames", Frames, "the frames in the other space, overscan in the "
                      "data window"),)
    params = (Param("invert", "bool", False, "map from the reference space back to the "
                    "plate's camera"),)

    def compute(self, ctx, frames, camera, fill=None):
        return {"frames": stabilise(frames, camera, ctx.params["invert"], ctx.node_id,
                                    fill)}


class TransformTracks(Node):
    """Move tracked polygons from plate coordinates into the camera's reference space,
    or with ``invert`` back; polygons of frames the camera did not register are lost
    (a warning names them)."""

    version = 1
    inputs = (Input("tracks", Tracks, "tracked polygons"),
              Input("camera", Camera, "the camera's image motion, covering every frame"))
    outputs = (Output("tracks", Tracks, "the polygons in the other space"),)
    params = (Param("invert", "bool", False, "map from the reference space back to the "
                    "plate"),)

    def compute(self, ctx, tracks, camera):
        have = set(camera.frames.tolist())
        missing = [int(f) for f in tracks.frames if int(f) not in have]
        if missing:
            raise ctx.error(f"the camera has no frame {missing[0]} (camera frames "
                            f"{format_frame_list(camera.frames.tolist())})")
        out, lost = transform_tracks(tracks, camera, ctx.params["invert"])
        if lost:
            ctx.warn(f"frames not registered by the camera lose their polygons: "
                     f"{format_frame_list(lost)}")
        return {"tracks": out}
