"""Motion exaggeration (thesis 7.4.2, eq. 7.29-7.31; docs/thesis.md items 18-19) and
direct pose overrides (Figure 7-12, right).

Exaggeration is a global transformation of the pose space.  The eigenmodel is built
from every pose component except the roots' translation (phi, r), each first
detrended (its least-squares line over time removed, so a joint that keeps spinning
does not own the first mode and get its drift doubled) and standardised (divided by
its standard deviation over time, since s is unitless and the rest are radians).  In
those units, with Z the centred samples and U the eigenvectors::

    Z' = Z U diag(f) U^T,   f = factor for the leading modes holding ``variance_kept``
                            of the variance, 1 for the rest (tracking noise)

which is eq. 7.29 corrected (as printed it scales by the eigenvalues themselves and
has U and U^+ the wrong way round).  Trend and scale are put back after.  Constraints
(eq. 7.30-7.31): a held feature holds every feature on its path to the root; the
weight matrix omega is 0 on held frames and ramps linearly back to 1, and
``V'' = V + omega * (V' - V)``.

Implementation note: V' - V is computed directly, as ``std * (Z U diag(f - 1) U^T)``,
so a factor of 1, a held frame and a component left out are the original bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import NodegraphError, ParamError
from ..graph.framelist import format_frame_list, parse_frame_list
from ..graph.node import Input, Node, Output, Param
from ..graph.types import Poses, Skeleton
from .pose import unwrap_pose_angles

# ----------------------------------------------------------------------------- eigenmodel


@dataclass(frozen=True)
class PoseEigenmodel:
    """PCA of detrended, standardised pose components (docs/thesis.md item 18).

    ``columns`` index the components used (zero-variance ones left out); ``slope``,
    ``intercept`` their linear trends over ``times``; ``std`` the standard deviation
    of the detrended signal; ``mean`` the mean of the standardised samples (about 0,
    the trend has an intercept); ``axes`` the eigenvectors as columns, by decreasing
    ``eigenvalues`` (variances in standardised units); ``rows`` the frames used
    (finite in every column).
    """

    columns: np.ndarray
    slope: np.ndarray
    intercept: np.ndarray
    std: np.ndarray
    mean: np.ndarray
    axes: np.ndarray
    eigenvalues: np.ndarray
    rows: np.ndarray

    @property
    def explained(self) -> np.ndarray:
        """Fraction of the total variance each mode holds."""
        total = self.eigenvalues.sum()
        return self.eigenvalues / total if total > 0 else np.zeros_like(self.eigenvalues)

    def standardise(self, values: np.ndarray, times: np.ndarray) -> np.ndarray:
        """``(frames, len(columns))`` standardised, detrended samples of ``values``."""
        v = np.asarray(values, dtype=np.float64)[:, self.columns]
        trend = self.intercept + np.outer(np.asarray(times, dtype=np.float64), self.slope)
        return (v - trend) / self.std

    def project(self, values: np.ndarray, times: np.ndarray, dims: int | None = None
                ) -> np.ndarray:
        """Coordinates ``(frames, dims)`` along the principal axes, centred on the mean."""
        z = self.standardise(values, times) - self.mean
        axes = self.axes if dims is None else self.axes[:, :dims]
        return z @ axes


def linear_trends(values: np.ndarray, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares line of each column over ``times``: ``(slope, intercept)``.

    Rows must be finite.  A single frame gives slope 0.
    """
    v = np.asarray(values, dtype=np.float64)
    t = np.asarray(times, dtype=np.float64)
    if len(t) < 2 or np.ptp(t) == 0:
        return np.zeros(v.shape[1]), v.mean(axis=0)
    tc = t - t.mean()
    slope = tc @ (v - v.mean(axis=0)) / (tc @ tc)
    intercept = v.mean(axis=0) - slope * t.mean()
    return slope, intercept


def white_noise_std(x: np.ndarray) -> np.ndarray:
    """Per-column std of the white noise in a smooth signal, from second differences.

    For white noise of std sigma, the second difference has std sqrt(6) sigma, while
    a motion smooth over a few frames contributes little to it; the median absolute
    deviation keeps the estimate robust to the odd fast event.
    """
    x = np.asarray(x, dtype=np.float64)
    if x.shape[0] < 3:
        return np.zeros(x.shape[1:])
    d2 = np.diff(x, n=2, axis=0)
    mad = np.median(np.abs(d2 - np.median(d2, axis=0)), axis=0)
    return 1.4826 * mad / np.sqrt(6.0)


def pose_eigenmodel(values: np.ndarray, times: np.ndarray, columns,
                    noise_floor: float = 0.0) -> PoseEigenmodel:
    """The eigenmodel of the chosen ``columns`` of ``values`` (docs/thesis.md item 18).

    Rows with a NaN in any chosen column are left out of the fit; columns whose
    detrended signal has no variance are left out of the model (nothing to scale).
    With ``noise_floor`` > 0, so are columns whose detrended std is below
    ``noise_floor`` times their white-noise std (:func:`white_noise_std`): standardising
    would lift such a component (a root that barely turns, fitted from noisy tracks)
    to unit variance and let its noise into the principal modes, to be exaggerated.
    """
    v = np.asarray(values, dtype=np.float64)
    t = np.asarray(times, dtype=np.float64)
    columns = np.asarray(columns, dtype=np.int64)
    rows = np.flatnonzero(np.isfinite(v[:, columns]).all(axis=1)) if columns.size else \
        np.zeros(0, np.int64)
    sub = v[np.ix_(rows, columns)]
    if len(rows) < 2:
        keep = np.zeros(len(columns), bool)
    else:
        slope, intercept = linear_trends(sub, t[rows])
        resid = sub - intercept - np.outer(t[rows], slope)
        std = resid.std(axis=0)
        # relative tolerance: a constant 1.0 scale leaves round-off, not variance
        keep = std > 1e-12 * np.maximum(1.0, np.abs(sub).max(axis=0))
        if noise_floor > 0:
            keep &= std > noise_floor * white_noise_std(sub)
    columns = columns[keep]
    if not columns.size:
        empty = np.zeros(0)
        return PoseEigenmodel(columns, empty, empty, empty, empty, np.zeros((0, 0)),
                              empty, rows)
    slope, intercept, std = slope[keep], intercept[keep], std[keep]
    z = (sub[:, keep] - intercept - np.outer(t[rows], slope)) / std
    mean = z.mean(axis=0)
    # only V is used: the thin SVD (a full one builds a frames x frames U, 15 s and
    # 3 GB at 20000 frames); full only when there are fewer frames than components,
    # so that V is still a whole basis
    _, sing, vt = np.linalg.svd(z - mean, full_matrices=len(rows) < len(columns))
    eig = np.zeros(len(columns))
    eig[:len(sing)] = sing ** 2 / max(len(rows) - 1, 1)
    return PoseEigenmodel(columns, slope, intercept, std, mean, vt.T, eig, rows)


def modes_for_variance(eigenvalues: np.ndarray, variance_kept: float) -> int:
    """How many leading modes together hold at least ``variance_kept`` of the variance."""
    eig = np.asarray(eigenvalues, dtype=np.float64)
    total = eig.sum()
    if total <= 0 or eig.size == 0:
        return 0
    cum = np.cumsum(eig) / total
    return int(min(np.searchsorted(cum, variance_kept - 1e-12) + 1, eig.size))


def exaggeration_delta(values: np.ndarray, times: np.ndarray, columns, factor: float,
                       variance_kept: float, noise_floor: float = 0.0
                       ) -> tuple[np.ndarray, PoseEigenmodel, int]:
    """V' - V of eq. 7.29 corrected (docs/thesis.md item 18), and the model and mode count.

    ``V' = V_mu + U diag(f) U^T (V - V_mu)`` in detrended, standardised units, f =
    ``factor`` for the leading modes holding ``variance_kept`` of the variance and 1
    for the rest; returned as the change ``std * ((Z - mu) U diag(f - 1) U^T)`` so that
    f = 1 changes nothing at all.  Zero outside the model's rows and columns.
    """
    v = np.asarray(values, dtype=np.float64)
    model = pose_eigenmodel(v, times, columns, noise_floor)
    delta = np.zeros_like(v)
    if not model.columns.size:
        return delta, model, 0
    modes = modes_for_variance(model.eigenvalues, variance_kept)
    gain = np.ones(len(model.columns))
    gain[:modes] = factor
    z = model.standardise(v[model.rows], np.asarray(times, dtype=np.float64)[model.rows])
    dz = (z - model.mean) @ model.axes @ np.diag(gain - 1.0) @ model.axes.T
    delta[np.ix_(model.rows, model.columns)] = dz * model.std
    return delta, model, modes


# ----------------------------------------------------------------------------- holds


def hold_weights(held: np.ndarray, frames: np.ndarray | None = None) -> np.ndarray:
    """One row of the weight matrix omega of eq. 7.30 (docs/thesis.md item 19).

    0 on held frames; elsewhere rising linearly with the distance (in frame numbers)
    to the nearest held frame, reaching 1 halfway between two held windows, and at a
    sequence end reaching 1 at that end.  No held frame at all: every weight is 1.
    """
    held = np.asarray(held, dtype=bool)
    n = len(held)
    f = np.arange(n, dtype=np.float64) if frames is None else np.asarray(frames, np.float64)
    if not held.any():
        return np.ones(n)
    idx = np.flatnonzero(held)
    free = np.flatnonzero(~held)
    k = np.searchsorted(idx, free)
    fi = f[free]
    fp = f[idx[np.maximum(k - 1, 0)]]           # nearest held frame before (if any)
    fn = f[idx[np.minimum(k, len(idx) - 1)]]    # and after (if any)
    with np.errstate(divide="ignore", invalid="ignore"):   # in the branches not taken
        between = np.minimum(fi - fp, fn - fi) / ((fn - fp) / 2.0)
        after = (fi - fp) / (f[-1] - fp)        # after the last held window
        before = (fn - fi) / (fn - f[0])        # before the first held window
    w = np.zeros(n)
    w[free] = np.where(k == 0, before, np.where(k == len(idx), after, between))
    return w


def held_labels(skeleton: Skeleton, labels, feature: str) -> list[str]:
    """Pose labels a hold on ``feature`` freezes: those of every feature on its path to
    the root (docs/thesis.md item 19); the root contributes theta and s (its phi and r are never
    exaggerated anyway)."""
    out = []
    for f in skeleton.path_to_root(feature):
        for lab in (f"{f}.theta", f"{f}.s"):
            if lab in labels:
                out.append(lab)
    return out


def frame_rows(frames, poses: Poses, where: str = "") -> tuple[list[int], list[int]]:
    """The frame numbers of ``frames`` (a frame-list string or a list of numbers, in
    the poses' own frame numbers) and their rows in ``poses``; ParamError (prefixed by
    ``where``) for a malformed list or frames outside the poses."""
    try:
        numbers = parse_frame_list(frames) if isinstance(frames, str) else \
            [int(x) for x in frames]
    except (ValueError, TypeError) as e:
        raise ParamError(f"{where}bad frames {frames!r}: {e}") from None
    row_of = {int(f): i for i, f in enumerate(poses.frames)}
    outside = [n for n in numbers if n not in row_of]
    if outside:
        raise ParamError(f"{where}frames {format_frame_list(outside)} are outside the "
                         f"poses' frames {format_frame_list(poses.frames)}")
    return numbers, [row_of[n] for n in numbers]


def parse_holds(holds, poses: Poses) -> np.ndarray:
    """``(frames, dims)`` bool: where each pose component is held (docs/thesis.md item 19).

    ``holds`` is a list of ``{"feature": name, "frames": "1010-1024"}`` (frames a frame
    list string, or a list of frame numbers, in the poses' own frame numbers).  An
    unknown feature, a malformed entry or a frame outside the poses is a ParamError.
    """
    mask = np.zeros(poses.values.shape, dtype=bool)
    if holds is None:
        return mask
    if isinstance(holds, dict):
        holds = [holds]
    if not isinstance(holds, list):
        raise ParamError(f"holds must be a list of {{'feature': ..., 'frames': ...}}, "
                         f"got {holds!r}")
    features = set(poses.skeleton.features)
    for k, hold in enumerate(holds):
        if not isinstance(hold, dict) or set(hold) - {"feature", "frames"} or \
                "feature" not in hold or "frames" not in hold:
            raise ParamError(f"holds[{k}] must be {{'feature': name, 'frames': "
                             f"'1010-1024'}}, got {hold!r}")
        name, frames = hold["feature"], hold["frames"]
        if not isinstance(name, str) or name not in features:
            raise ParamError(f"holds[{k}]: unknown feature {name!r}; the skeleton has "
                             f"{', '.join(sorted(features))}")
        _, rows = frame_rows(frames, poses, f"holds[{k}] ({name}): ")
        for lab in held_labels(poses.skeleton, poses.labels, name):
            mask[rows, poses.labels.index(lab)] = True
    return mask


def exaggeration_components(poses: Poses) -> list[int]:
    """Columns the eigenmodel uses: every component but the roots' phi and r."""
    roots = {t.root for t in poses.skeleton.trees}
    return [i for i, lab in enumerate(poses.labels)
            if not (lab.endswith((".phi", ".r")) and lab.rsplit(".", 1)[0] in roots)]


def exaggerate_poses(poses: Poses, factor: float = 2.0, variance_kept: float = 0.9,
                     holds=None, noise_floor: float = 3.0) -> Poses:
    """Motion exaggeration under constraints, eq. 7.29-7.31 corrected (docs/thesis.md items 18-19).

    ``V'' = V + omega * (V' - V)``.  The result's ``annotations["exaggeration"]``
    records the factor, the number of modes scaled, the explained variance per mode,
    the components used and the held frames per component (frame-list strings).
    """
    if not 0.0 < variance_kept <= 1.0:
        raise ParamError(f"variance_kept must be in (0, 1], got {variance_kept!r}")
    mask = parse_holds(holds, poses)
    columns = exaggeration_components(poses)
    base = unwrap_pose_angles(poses.values, poses.labels)
    delta, model, modes = exaggeration_delta(base, poses.times, columns, factor,
                                             variance_kept, noise_floor)
    weights = np.ones(poses.values.shape)
    for j in range(weights.shape[1]):
        if mask[:, j].any():
            weights[:, j] = hold_weights(mask[:, j], poses.frames)
    values = base + weights * delta
    annotations = dict(poses.annotations)
    annotations["exaggeration"] = {
        "factor": float(factor), "variance_kept": float(variance_kept),
        "noise_floor": float(noise_floor), "modes": int(modes),
        "explained": [float(x) for x in model.explained],
        "components": [poses.labels[i] for i in model.columns],
        "holds": {poses.labels[j]: format_frame_list(poses.frames[mask[:, j]])
                  for j in range(mask.shape[1]) if mask[:, j].any()},
    }
    return poses.replace(values=values, annotations=annotations)


# ----------------------------------------------------------------------------- overrides


def resolve_component(poses: Poses, component: str) -> int:
    """Column of ``component``: a pose label, or a feature name meaning its theta."""
    for name in (component, f"{component}.theta"):
        if name in poses.labels:
            return poses.labels.index(name)
    raise ParamError(f"unknown pose component {component!r}; the poses have "
                     f"{', '.join(poses.labels)}")


def override_values(frames: np.ndarray, values=None, keys=None,
                    interpolation: str = "linear") -> np.ndarray:
    """The new values at ``frames`` from ``values`` or keyframes ``keys``.

    ``values``: one number (every frame) or a list with one per frame.  ``keys``:
    ``[[frame, value], ...]``; ``interpolation`` ``linear`` (np.interp) or ``cubic``
    (a natural cubic spline, scipy's CubicSpline); before the first and after the last
    key the end values are held.
    """
    frames = np.asarray(frames, dtype=np.float64)
    if (values is None) == (keys is None):
        raise ParamError("give exactly one of values or keys")
    if values is not None:
        if isinstance(values, (int, float)) and not isinstance(values, bool):
            return np.full(len(frames), float(values))
        try:
            arr = np.asarray(values, dtype=np.float64)
        except (TypeError, ValueError):
            raise ParamError("values must be a number or a list of numbers") from None
        if arr.ndim != 1 or len(arr) != len(frames):
            raise ParamError(f"values has {arr.size} entries for {len(frames)} frames")
        return arr
    try:
        k = np.asarray(keys, dtype=np.float64)
    except (TypeError, ValueError):
        raise ParamError("keys must be a list of [frame, value] pairs") from None
    if k.ndim != 2 or k.shape[1] != 2 or len(k) < 1:
        raise ParamError(f"keys must be a list of [frame, value] pairs, got {keys!r}")
    order = np.argsort(k[:, 0], kind="stable")
    kf, kv = k[order, 0], k[order, 1]
    if np.any(np.diff(kf) == 0):
        raise ParamError("keys has two values for one frame")
    if interpolation == "linear" or len(kf) < 3:
        return np.interp(frames, kf, kv)
    if interpolation == "cubic":
        from scipy.interpolate import CubicSpline
        spline = CubicSpline(kf, kv, bc_type="natural")
        return np.where(frames < kf[0], kv[0],
                        np.where(frames > kf[-1], kv[-1], spline(np.clip(frames, kf[0], kf[-1]))))
    raise ParamError(f"interpolation must be 'linear' or 'cubic', got {interpolation!r}")


def override_pose(poses: Poses, component: str, frames=None, values=None, keys=None,
                  interpolation: str = "linear", mode: str = "set") -> Poses:
    """Overwrite (``mode="set"``) or offset (``"add"``) one component over frames.

    ``frames`` is a frame list (plate frame numbers); unset, it is every frame for
    ``values`` and the keys' span for ``keys``.  E.g. Figure 7-12 (right): the last
    joint of the contraption spun from 0 to 2 pi over the first 50 frames is
    ``keys=[[1001, 0], [1050, 6.2832]]``.  Frames outside the poses are a ParamError.
    """
    col = resolve_component(poses, component)
    if mode not in ("set", "add"):
        raise ParamError(f"mode must be 'set' or 'add', got {mode!r}")
    if frames is None:
        if keys is not None and values is None:
            try:
                kf = [float(k[0]) for k in keys]
            except (TypeError, ValueError, IndexError, KeyError):
                raise ParamError("keys must be a list of [frame, value] pairs") from None
            if not kf:
                raise ParamError("keys is empty: give at least one [frame, value] pair")
            frames = [int(f) for f in poses.frames if min(kf) <= f <= max(kf)]
        else:
            frames = [int(f) for f in poses.frames]
    numbers, rows = frame_rows(frames, poses)
    new = override_values(np.array(numbers), values, keys, interpolation)
    out = np.array(poses.values, copy=True)
    out[rows, col] = new if mode == "set" else out[rows, col] + new
    return poses.replace(values=out)


# ----------------------------------------------------------------------------- nodes


class Exaggerate(Node):
    """Exaggerate the principal motions of the pose space (thesis 7.4.2, docs/thesis.md items 18-19).

    PCA of the detrended, standardised pose components (roots' phi and r left out);
    the leading modes holding ``variance_kept`` of the variance are scaled by
    ``factor``, the rest (noise) kept.  Held features (and their ancestors) follow the
    original over their frames, blending back to the exaggeration linearly.
    """

    version = 3
    inputs = (Input("poses", Poses, "pose vectors to exaggerate"),)
    outputs = (Output("poses", Poses, "exaggerated poses"),)
    params = (
        Param("factor", "float", 2.0, "F: scale of the principal modes (1: unchanged, 2: "
              "twice the motion about the mean pose)"),
        Param("variance_kept", "float", 0.9, "fraction of the variance the scaled "
              "(principal) modes hold; the rest count as noise", min=1e-6, max=1.0),
        Param("holds", "json", [], "features kept at their original pose over frame "
              "ranges (plate frame numbers; a held feature also holds its parents up to the "
              "root), blending back to the exaggeration linearly between holds: "
              "[{\"feature\": \"foot_l\", \"frames\": \"1010-1024\"}]"),
        Param("noise_floor", "float", 3.0, "components whose motion is below this many "
              "times their frame-to-frame noise are left unchanged (0: use all)", min=0.0),
    )

    def compute(self, ctx, poses):
        try:
            return {"poses": exaggerate_poses(poses, ctx.params["factor"],
                                              ctx.params["variance_kept"],
                                              ctx.params["holds"],
                                              ctx.params["noise_floor"])}
        except NodegraphError as e:
            raise ctx.error(str(e)) from None


class OverridePose(Node):
    """Set (or offset) one pose component over a frame range (thesis Figure 7-12, right).

    From ``values`` (one number, or one per frame) or keyframes ``keys``
    ([[frame, value], ...], linear or cubic, end values held outside the keys).
    """

    version = 1
    inputs = (Input("poses", Poses, "pose vectors to edit"),)
    outputs = (Output("poses", Poses, "edited poses"),)
    params = (
        Param("component", "str", None, "pose label (e.g. yellow.theta) or feature name "
              "(its theta)", required=True),
        Param("frames", "frames", None, "frames to edit (default: all for values, the "
              "keys' span for keys)", nullable=True),
        Param("values", "json", None, "a number for every frame edited, or a list with one "
              "value per frame edited (give values or keys)", nullable=True),
        Param("keys", "json", None, "keyframes [[frame, value], ...] in plate frame "
              "numbers; the end values hold outside them (give values or keys)",
              nullable=True),
        Param("interpolation", "str", "linear", "between keys",
              choices=("linear", "cubic")),
        Param("mode", "str", "set", "set the component, or add to it",
              choices=("set", "add")),
    )

    def compute(self, ctx, poses):
        p = ctx.params
        try:
            return {"poses": override_pose(poses, p["component"], p["frames"], p["values"],
                                           p["keys"], p["interpolation"], p["mode"])}
        except NodegraphError as e:
            raise ctx.error(str(e)) from None
