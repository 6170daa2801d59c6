"""Re-timing: the thesis's transfer function T(t) and poses resampled through it (7.7).

``TimeMap`` builds T(t) (output frame -> source time) in one of three ways
(docs/thesis.md item 20): the identity; a keyframed curve as in a compositor's time-warp node
(piecewise linear or monotone cubic); or driven by temporal salience (docs/thesis.md item 21).
``Retime`` interpolates poses at the fractional source times T(t).

T(t) is data, never code: keys are numbers in the graph file, not an expression.
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicSpline, PchipInterpolator
from scipy.signal import argrelmin, savgol_filter

from ..graph.framelist import parse_frame_list
from ..graph.node import Input, Node, Output, Param
from ..graph.types import Poses, TimeMap, Tracks
from .plots import PLOT_PATH_PARAM, plot_figure

MODES = ("identity", "keys", "salience")
KEY_INTERPOLATIONS = ("linear", "monotone")
SPLITS = ("speed_minima", "acceleration")
POSE_INTERPOLATIONS = ("linear", "cubic")


# ----------------------------------------------------------------------------- keyed T(t)


def keyed_times(keys, frames, interpolation: str = "linear") -> np.ndarray:
    """Source times at output ``frames`` from time-warp ``keys`` (docs/thesis.md item 20).

    ``keys`` is ``[[output_frame, source_time], ...]`` (any order, output frames
    distinct).  ``interpolation`` is ``"linear"`` (piecewise linear) or ``"monotone"``
    (monotone cubic: scipy's PCHIP, which never overshoots, so a curve through rising
    keys never runs backwards in time).  Outside the keys the end values are held, as
    a compositor's time-warp curve does by default.
    """
    k = np.asarray(keys, dtype=np.float64).reshape(-1, 2)
    if len(k) == 0:
        raise ValueError("keys: at least one [output_frame, source_time] pair is needed")
    if not np.isfinite(k).all():
        raise ValueError("keys: every key must be two finite numbers")
    k = k[np.argsort(k[:, 0], kind="stable")]
    if np.any(np.diff(k[:, 0]) == 0):
        raise ValueError("keys: two keys share one output frame")
    f = np.asarray(frames, dtype=np.float64)
    if len(k) == 1:
        return np.full(f.shape, k[0, 1])
    if interpolation == "linear" or len(k) == 2:
        return np.interp(f, k[:, 0], k[:, 1])
    if interpolation != "monotone":
        raise ValueError(f"unknown interpolation {interpolation!r}")
    curve = PchipInterpolator(k[:, 0], k[:, 1], extrapolate=False)
    return curve(np.clip(f, k[0, 0], k[-1, 0]))


# ----------------------------------------------------------------------------- salience


def feature_centroids(tracks: Tracks) -> dict[str, np.ndarray]:
    """Each feature's trajectory: its polygon's vertex mean per frame, ``(T, 2)``, NaN if absent."""
    out = {}
    for name, poly in tracks.polygons.items():
        with np.errstate(invalid="ignore"):
            c = np.nanmean(np.where(np.isfinite(poly), poly, np.nan), axis=1) \
                if np.isfinite(poly).any() else np.full((len(poly), 2), np.nan)
        out[name] = c
    return out


def _fill_gaps(x: np.ndarray) -> np.ndarray:
    """Linearly interpolate NaN rows of a ``(T, d)`` signal (ends held)."""
    x = np.array(x, dtype=np.float64)
    t = np.arange(len(x))
    for j in range(x.shape[1]):
        good = np.isfinite(x[:, j])
        if good.sum() == 0:
            x[:, j] = 0.0
        elif not good.all():
            x[:, j] = np.interp(t, t[good], x[good, j])
    return x


def smooth_segments(trajectory, smoothing: int = 7, split: str = "speed_minima",
                    min_segment: int = 4, accel_threshold: float = 2.0) -> list[tuple[int, int]]:
    """Split a trajectory ``(T, 2)`` into smooth segments (docs/thesis.md item 21).

    The stand-in for chapter 6's streak-lines: the path is smoothed (Savitzky-Golay,
    window ``smoothing`` frames, since derivatives of a tracked signal need it), then
    cut at local minima of speed (``split="speed_minima"``: where a swing turns or a
    foot plants) or at frames whose acceleration exceeds ``accel_threshold`` times its
    median (``"acceleration"``: impacts).  Cuts closer than ``min_segment`` frames to
    the previous one are dropped.  Returns ``[(start, end), ...]`` row indices, end
    inclusive, consecutive segments sharing their boundary frame.
    """
    x = _fill_gaps(trajectory)
    T = len(x)
    if T < 3:
        return [(0, max(T - 1, 0))]
    win = min(int(smoothing) | 1, T if T % 2 else T - 1)
    if win >= 5:
        x = savgol_filter(x, win, 3, axis=0, mode="interp")
    v = np.gradient(x, axis=0)
    speed = np.hypot(v[:, 0], v[:, 1])
    if split == "speed_minima":
        cuts = list(argrelmin(speed, order=max(1, int(min_segment) // 2))[0])
        # a plateau of rest (a planted foot) has no strict minimum: cut at its middle
        still = speed <= 0.05 * max(np.median(speed), 1e-9)
        if still.any():
            edges = np.flatnonzero(np.diff(np.r_[0, still.astype(np.int8), 0]))
            cuts += [(a + b - 1) // 2 for a, b in zip(edges[::2], edges[1::2])]
    elif split == "acceleration":
        acc = np.gradient(v, axis=0)
        amag = np.hypot(acc[:, 0], acc[:, 1])
        high = amag > float(accel_threshold) * max(np.median(amag), 1e-9)
        edges = np.flatnonzero(np.diff(np.r_[0, high.astype(np.int8), 0]))
        cuts = [a + int(np.argmax(amag[a:b])) for a, b in zip(edges[::2], edges[1::2])]
    else:
        raise ValueError(f"unknown split {split!r}")
    bounds = [0]
    for c in sorted(set(int(c) for c in cuts)):
        if c - bounds[-1] >= min_segment and (T - 1) - c >= min_segment:
            bounds.append(c)
    bounds.append(T - 1)
    return list(zip(bounds[:-1], bounds[1:]))


def segment_salience(n_frames: int, segments, floor: float = 0.05) -> np.ndarray:
    """Temporal salience per frame from smooth segments (thesis 7.7, docs/thesis.md item 21).

    Within each segment salience is 1 at both ends and falls linearly to ``floor`` half
    way ("high at the streak-line origin, decaying to a minimum halfway, increasing
    again towards its terminus").  A frame on a boundary takes the larger value.
    """
    s = np.full(n_frames, floor, dtype=np.float64)
    for a, b in segments:
        if b <= a:
            s[a] = 1.0
            continue
        t = np.arange(a, b + 1)
        half = 0.5 * (b - a)
        to_end = np.minimum(t - a, b - t) / half            # 0 at the ends, 1 half way
        s[a:b + 1] = np.maximum(s[a:b + 1], 1.0 - (1.0 - floor) * to_end)
    return s


def tracks_salience(tracks: Tracks, smoothing: int = 7, split: str = "speed_minima",
                    min_segment: int = 4, accel_threshold: float = 2.0,
                    floor: float = 0.05) -> np.ndarray:
    """Temporal salience of the whole subject per tracks row: the mean over features of
    :func:`segment_salience` of each feature's trajectory (docs/thesis.md item 21)."""
    per = []
    for name, c in feature_centroids(tracks).items():
        if not np.isfinite(c).any():
            continue
        segs = smooth_segments(c, smoothing, split, min_segment, accel_threshold)
        per.append(segment_salience(len(c), segs, floor))
    if not per:
        return np.ones(tracks.n_frames)
    return np.mean(per, axis=0)


def salience_times(source_frames, salience, n_out: int) -> np.ndarray:
    """Salience-driven T(t): ``n_out`` source times sampling the inverse of the
    cumulative salience (thesis 7.7, docs/thesis.md item 21).

    The cumulative salience C rises fastest where salience is high, so equal steps in C
    land close together in time there: T dwells on the salient instants (the ends of
    smooth segments) and hurries through the middles.  The first and last output
    frames map to the first and last source frames; T is monotone.
    """
    f = np.asarray(source_frames, dtype=np.float64)
    s = np.asarray(salience, dtype=np.float64)
    if len(f) == 1 or n_out == 1:
        return np.full(int(n_out), f[0])
    # C at frame k is the trapezoid integral of salience up to it: piecewise linear in t
    C = np.concatenate([[0.0], np.cumsum(0.5 * (s[1:] + s[:-1]) * np.diff(f))])
    targets = np.linspace(0.0, C[-1], int(n_out))
    return np.interp(targets, C, f)


# ----------------------------------------------------------------------------- T(t) builder


def build_timemap(mode: str = "identity", tracks: Tracks | None = None, keys=None,
                  interpolation: str = "linear", frames=None, smoothing: int = 7,
                  split: str = "speed_minima", min_segment: int = 4,
                  accel_threshold: float = 2.0, floor: float = 0.05) -> TimeMap:
    """T(t) for ``mode`` (docs/thesis.md items 20-21); ``frames`` are the output frames.

    Default output frames: the tracks' frames (identity, salience) or the keys' span of
    output frames (keys).  Salience maps the same number of output frames onto the
    tracks' span; its annotations carry the salience curve and the segments' ends.
    """
    frames = None if frames is None else np.asarray(frames, dtype=np.int64)
    if mode == "identity":
        if frames is None:
            if tracks is None:
                raise ValueError("identity: give output frames or connect tracks")
            frames = tracks.frames
        return TimeMap(frames, frames.astype(np.float64), {"mode": "identity"})
    if mode == "keys":
        if not keys:
            raise ValueError("keys: the keys param is empty")
        k = np.asarray(keys, dtype=np.float64).reshape(-1, 2)
        if frames is None:
            lo, hi = int(np.ceil(k[:, 0].min())), int(np.floor(k[:, 0].max()))
            frames = np.arange(lo, hi + 1)
        return TimeMap(frames, keyed_times(k, frames, interpolation),
                       {"mode": "keys", "interpolation": interpolation})
    if mode == "salience":
        if tracks is None:
            raise ValueError("salience: connect tracks")
        sal = tracks_salience(tracks, smoothing, split, min_segment, accel_threshold, floor)
        if frames is None:
            frames = tracks.frames
        times = salience_times(tracks.frames, sal, len(frames))
        return TimeMap(frames, times, {"mode": "salience",
                                       "salience": [float(v) for v in sal],
                                       "salience_frames": [int(v) for v in tracks.frames]})
    raise ValueError(f"unknown mode {mode!r}")


# ----------------------------------------------------------------------------- Retime


def interpolate_rows(times, values, at, interpolation: str = "linear") -> np.ndarray:
    """``values`` ``(n, d)`` sampled at increasing ``times``, evaluated at ``at``.

    Linear, or a C2 cubic spline (``"cubic"``) for smoother slow motion.  Angles in
    poses are unwrapped already (eq. 7.25 notes), so plain interpolation is right.
    ``at`` is clamped to the sampled span: re-timing never extrapolates a pose.
    """
    times = np.asarray(times, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)
    at = np.clip(np.asarray(at, dtype=np.float64), times[0], times[-1])
    if len(times) == 1:
        return np.repeat(values, len(at), axis=0)
    if interpolation == "cubic" and len(times) >= 3:
        return CubicSpline(times, values, axis=0)(at)
    if interpolation not in POSE_INTERPOLATIONS:
        raise ValueError(f"unknown interpolation {interpolation!r}")
    return np.stack([np.interp(at, times, values[:, j]) for j in range(values.shape[1])], 1) \
        if values.shape[1] else np.zeros((len(at), 0))


def retime_poses(poses: Poses, timemap: TimeMap, interpolation: str = "linear") -> Poses:
    """Poses at T(t) for each output frame t of ``timemap`` (thesis 7.7).

    The timemap's source times are on the input poses' own frame axis
    (``poses.frames``), so re-timing re-timed poses composes the two maps: the output's
    ``times`` are the input's times interpolated there (equal to T(t) for poses that
    were not re-timed before).  Layers are resampled to the nearest input row.
    Output ``frames`` are the timemap's frames.
    """
    src = poses.frames.astype(np.float64)
    if np.any(np.diff(src) <= 0):
        raise ValueError("poses frames must increase")
    at = timemap.times
    values = interpolate_rows(src, poses.values, at, interpolation)
    times = np.interp(np.clip(at, src[0], src[-1]), src, poses.times)
    layers = None
    if poses.layers is not None:
        # nearest input row, ties to the later one (np.rint would round half to even)
        nearest = np.clip(np.floor(np.interp(at, src, np.arange(len(src))) + 0.5).astype(int),
                          0, len(src) - 1)
        layers = {k: np.asarray(v)[nearest] for k, v in poses.layers.items()}
    ann = dict(poses.annotations)
    ann["retime"] = {"interpolation": interpolation, "mode": timemap.annotations.get("mode")}
    return poses.replace(values=values, frames=timemap.frames, times=times, layers=layers,
                         annotations=ann)


# ----------------------------------------------------------------------------- nodes


def _check_keys(value):
    if value is None:
        return
    if not isinstance(value, list) or not all(
            isinstance(k, list) and len(k) == 2
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in k)
            for k in value):
        raise ValueError("keys must be a list of [output_frame, source_time] number pairs")


class TimeMapNode(Node):
    """The transfer function T(t): output frame -> source time (thesis 7.7).

    ``identity`` renders every frame as it was; ``keys`` is a compositor's time-warp
    curve through ``[[output_frame, source_time], ...]`` (linear or monotone cubic,
    end values held); ``salience`` samples the inverse of the cumulative temporal
    salience of the tracks (high at the ends of each feature's smooth segments, lowest
    half way), dwelling on the salient instants.
    """

    type_name = "TimeMap"
    version = 1
    inputs = (Input("tracks", Tracks, "feature trajectories (default span; salience)",
                    optional=True),)
    outputs = (Output("timemap", TimeMap, "source time per output frame"),)
    params = (
        Param("mode", "str", "identity", "how T(t) is made", choices=MODES),
        Param("keys", "json", None, "time-warp keys [[output_frame, source_time], ...] "
              "(mode keys)", nullable=True, validate=_check_keys),
        Param("interpolation", "str", "linear", "between keys: linear or monotone cubic",
              choices=KEY_INTERPOLATIONS),
        Param("frames", "frames", None, "output frames (default: the tracks' frames, or "
              "the keys' span)", nullable=True),
        Param("smoothing", "int", 7, "salience: Savitzky-Golay window (frames) before "
              "speeds are taken", min=1, max=101),
        Param("split", "str", "speed_minima", "salience: cut trajectories at speed minima "
              "or at acceleration peaks", choices=SPLITS),
        Param("min_segment", "int", 4, "salience: shortest smooth segment (frames)",
              min=1),
        Param("accel_threshold", "float", 2.0, "salience, split acceleration: cut where "
              "acceleration exceeds this multiple of its median", min=0.0),
        Param("floor", "float", 0.05, "salience half way along a segment (1 at its ends)",
              min=1e-3, max=1.0),
    )

    def compute(self, ctx, tracks=None):
        p = dict(ctx.params)
        frames = p.pop("frames")
        frames = parse_frame_list(frames) if frames else None
        try:
            tm = build_timemap(tracks=tracks, frames=frames, **p)
        except ValueError as e:
            raise ctx.error(str(e)) from None
        return {"timemap": tm}


class Retime(Node):
    """Poses re-sampled at the source times of a TimeMap (thesis 7.7).

    Each output frame t gets the pose interpolated at T(t) (linear or cubic); the
    output poses record T(t) as their source times, which Retexture uses to pick
    texture near in time, so no timemap is needed downstream.
    """

    version = 1
    inputs = (Input("poses", Poses, "poses to re-time"),
              Input("timemap", TimeMap, "output frame -> source time"))
    outputs = (Output("poses", Poses, "poses at the timemap's frames, times = source times"),)
    params = (Param("interpolation", "str", "linear", "pose interpolation between frames",
                    choices=POSE_INTERPOLATIONS),)

    def compute(self, ctx, poses, timemap):
        try:
            return {"poses": retime_poses(poses, timemap, ctx.params["interpolation"])}
        except ValueError as e:
            raise ctx.error(str(e)) from None


# ----------------------------------------------------------------------------- plot


def plot_timemap(path: str, timemap: TimeMap, title: str = "") -> None:
    """The transfer function T(t) in blue over the identity in red, as Figure 7-14
    (right); with the salience curve underneath when the map carries one."""
    sal = timemap.annotations.get("salience")
    rows = 2 if sal else 1
    with plot_figure(path, rows, 1, figsize=(7, 3.2 * rows), squeeze=False) as (fig, axes):
        ax = axes[0, 0]
        out = np.asarray(timemap.frames, np.float64)
        src = np.asarray(timemap.times, np.float64)
        # the identity maps the output span onto the source span, for maps that rename frames
        ax.plot(out, np.linspace(src[0], src[-1], len(out)) if len(out) > 1 else src,
                color="tab:red", lw=1, label="identity")
        ax.plot(out, src, color="tab:blue", lw=1.5, marker="." if len(out) <= 30 else None,
                label="T(t)")
        ax.set_xlabel("output frame t")
        ax.set_ylabel("source time T(t)")
        ax.legend(loc="upper left", frameon=False)
        ax.set_title(title or f"T(t), mode {timemap.annotations.get('mode', '?')}")
        if sal:
            ax2 = axes[1, 0]
            ax2.plot(timemap.annotations["salience_frames"], sal, color="black", lw=1)
            for t in src:
                ax2.axvline(t, color="tab:blue", lw=0.6, alpha=0.6)
            ax2.set_xlabel("source frame")
            ax2.set_ylabel("temporal salience")


class PlotTimeMap(Node):
    """Plot a TimeMap: T(t) (blue) against the identity (red), as Figure 7-14 (right),
    and the temporal salience with the sampled instants when it has one."""

    version = 1
    inputs = (Input("timemap", TimeMap, "the map to plot"),)
    outputs = ()
    params = (PLOT_PATH_PARAM,
              Param("title", "str", "", "figure title"))

    def compute(self, ctx, timemap):
        plot_timemap(ctx.params["path"], timemap, ctx.params["title"])
        return {}
