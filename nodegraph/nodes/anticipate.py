"""Anticipation (thesis 7.4.1, eq. 7.26-7.28; docs/thesis.md items 14-17) and the
cartoon animation filter of Wang, Drucker, Agrawala and Cohen (SIGGRAPH 2006).

The anticipation filter works on one pose component at a time (a 1-D signal over the
frames).  It runs in two stages:

1. **Windows** (docs/thesis.md item 14): the signal is smoothed by a Savitzky-Golay filter,
   which also gives its derivatives p', p'', p'''; a window is a maximal run of frames
   where |p''| exceeds a threshold for at least ``min_frames`` frames.  The threshold is
   relative by default: a fraction of the component's own acceleration scale (the
   median of |p''| over the sequence), never below 4 standard deviations of the noise
   in p'' (estimated from the smoothing residual), so the same default finds the big
   motion changes of an angle in radians and of a translation in pixels alike, and
   not the jitter of a part at rest.  A window holding several changes of direction
   (a sudden burst next to a turning point) is cut halfway between them, one window
   per turning point, so one edit cannot erase the next event.  NaN gaps split
   the signal into runs that are processed independently (nothing is invented across a
   gap).
2. **Edit** (docs/thesis.md items 15-17), per window: tau is argmin |p'| when p' changes sign in
   the window (case 1, a turning point) and argmax |p'''| otherwise (case 2, a sudden
   change of thrust); the working interval is [tau, tau + omega], tau + omega the
   window's last frame.  Five landmarks, with pause ``rho``, skew ``s`` and catch-up
   ``r`` fractions of omega (0 <= rho <= s <= r <= 1)::

       L1 = (tau,           p(tau))
       L2 = (tau + rho*w,   p(tau))                         pause
       L3 = (tau + s*w,     p(tau) - sign(p''(tau)) * E)    recoil, E = eps*|p''(tau)|
       L4 = (tau + r*w,     p(tau))                         release
       L5 = (tau + w,       p(tau + w))                     rejoin the original

   L1 and L5 take the raw signal (so the edit does not step at either end), p''(tau)
   the smoothed one.  The new curve is a line L1->L2 (pause, eq. 7.26), a Catmull-Rom
   spline through L2, L3, L4 (eq. 7.27 with its matrix corrected) and a cubic Hermite
   L4->L5 (eq. 7.28) whose end tangents are the Catmull-Rom end tangent at L4 and the
   original's finite-difference velocity at L5, both scaled to the segment's duration,
   so the edit rejoins the original with matching value and slope (C1).

The catch-up (issue 12, a project addition): with the working interval ending where
the window does, a turning point's catch-up L4 -> L5 can last under a frame, and the
edited frames then jump onto the original (a pop, not animation; Williams's third rule
has the anticipation slower than the action, and even a snapping action drawn).  So
the landmarks L1-L4 keep their timing from the window, and L5 moves later, onto the
first frame where the catch-up lasts ``min_catch_up`` frames, stays under ``max_snap``
times the original's largest speed and lands on the original within ``max_join`` of the
component's range as the frames show it (:func:`sampled_join`), never past the next
event's tau.  Where two events crowd too close for that, the recoil is moved earlier
(the pause, recoil and release scaled towards tau); where even that leaves no room the
window is left alone rather than popped.  Growing the interval, not only starting the
recoil earlier, because the original's own motion after a turning point is what the
catch-up must rejoin: the later it rejoins, the gentler it can be.

Units of ``emphasis`` (eps): p'' is in the component's units per frame^2, so eps is in
frames^2 and E comes out in the component's own units.  One way to read it: from rest,
an acceleration a covers a*T^2/2 in T frames, so eps = T^2/2 recoils as far as the
signal's own acceleration at tau would carry it in T frames.  The default (8 frames^2,
T = 4 frames) gives a recoil of a few tens of percent of a metronome's swing; the
thesis's Figure 7-7 used eps = 150 in its own (unstated) units.  At a sudden flick
|p''| is many times its usual size, so E is capped (``max_recoil``, a project
addition) at half of how far the original moves over the working interval.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.signal import savgol_filter

from ..errors import NodegraphError, ParamError
from ..graph.node import Input, Node, Output, Param
from ..graph.types import Poses
from .pose import unwrap_pose_angles

# ----------------------------------------------------------------------------- blending

#: Catmull-Rom blending matrix of eq. 7.27, corrected (docs/thesis.md item 17): rows weight the
#: control points [P0 P1 P2 P3], columns multiply [c^3 c^2 c 1].  The printed last row
#: [1, -0.5, 0, 0] makes the c^3 column sum to 0.5, so the curve would not end at P2.
CATMULL_ROM_MATRIX = np.array([[-0.5, 1.0, -0.5, 0.0],
                               [1.5, -2.5, 0.0, 1.0],
                               [-1.5, 2.0, 0.5, 0.0],
                               [0.5, -0.5, 0.0, 0.0]])

#: eq. 7.27 exactly as printed (kept to show what the correction fixes; never used).
CATMULL_ROM_MATRIX_PRINTED = np.array([[-0.5, 1.0, -0.5, 0.0],
                                       [1.5, -2.5, 0.0, 1.0],
                                       [-1.5, 2.0, 0.5, 0.0],
                                       [1.0, -0.5, 0.0, 0.0]])

#: Hermite blending matrix of eq. 7.28: rows weight [P0 P1 T0 T1], columns [c^3 c^2 c 1].
HERMITE_MATRIX = np.array([[2.0, -3.0, 0.0, 1.0],
                           [-2.0, 3.0, 0.0, 0.0],
                           [1.0, -2.0, 1.0, 0.0],
                           [1.0, -1.0, 0.0, 0.0]])


def blend(geometry: np.ndarray, matrix: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Evaluate ``G M [c^3 c^2 c 1]^T`` (the form of eq. 7.27 and 7.28).

    ``geometry`` is ``(4, dims)`` (one control point or tangent per row), ``matrix``
    ``(4, 4)``, ``c`` the curve parameter(s) in [0, 1].  Returns ``(len(c), dims)``.
    """
    c = np.atleast_1d(np.asarray(c, dtype=np.float64))
    powers = np.stack([c ** 3, c ** 2, c, np.ones_like(c)])       # (4, n)
    weights = matrix @ powers                                      # (4, n): per point
    return weights.T @ np.asarray(geometry, dtype=np.float64)


def blend_derivative(geometry: np.ndarray, matrix: np.ndarray, c: np.ndarray) -> np.ndarray:
    """d/dc of :func:`blend` (tangent of the curve with respect to its parameter)."""
    c = np.atleast_1d(np.asarray(c, dtype=np.float64))
    powers = np.stack([3 * c ** 2, 2 * c, np.ones_like(c), np.zeros_like(c)])
    return (matrix @ powers).T @ np.asarray(geometry, dtype=np.float64)


def hermite_segment(t0: float, t1: float, y0: float, y1: float, m0: float, m1: float,
                    t: np.ndarray) -> np.ndarray:
    """Cubic Hermite in time from (t0, y0) to (t1, y1) with slopes m0, m1 (per frame).

    Eq. 7.28 with c = (t - t0)/(t1 - t0); the slopes are scaled by the segment's
    duration to become the tangents dy/dc the blending matrix expects.
    """
    h = t1 - t0
    c = (np.asarray(t, dtype=np.float64) - t0) / h
    geometry = np.array([[y0], [y1], [m0 * h], [m1 * h]])
    return blend(geometry, HERMITE_MATRIX, c)[:, 0]


# ----------------------------------------------------------------------------- derivatives


def smoothed_derivatives(signal: np.ndarray, window: int, polyorder: int = 3
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The smoothed signal and its first three derivatives per frame (docs/thesis.md item 14).

    Savitzky-Golay (scipy.signal.savgol_filter, ``mode="interp"`` so the ends are fitted
    rather than padded) with an odd ``window``; ``window`` of 0 uses plain central
    differences (np.gradient) on the raw signal, for clean analytic data.  The signal
    must be finite.
    """
    x = np.asarray(signal, dtype=np.float64)
    if window == 0 or len(x) < 3:
        d1 = np.gradient(x) if len(x) > 1 else np.zeros_like(x)
        d2 = np.gradient(d1) if len(x) > 1 else np.zeros_like(x)
        d3 = np.gradient(d2) if len(x) > 1 else np.zeros_like(x)
        return x.copy(), d1, d2, d3
    window = min(window, len(x) if len(x) % 2 else len(x) - 1)
    polyorder = min(polyorder, window - 1)
    out = [savgol_filter(x, window, polyorder, deriv=k, delta=1.0, mode="interp")
           for k in range(4)]
    return out[0], out[1], out[2], out[3]


def acceleration_scale(acceleration: np.ndarray) -> float:
    """A robust size of a component's acceleration: the median of |p''|.

    The median, not a high percentile or the maximum: a few sudden bursts (a flick of
    a metronome's beater, a tracking glitch) would set those, and the ordinary turning
    points of the motion would then fall below any fraction of it.  A component at
    rest most of the time has a median near its noise; :func:`noise_acceleration`
    keeps the threshold above that.
    """
    a = np.abs(np.asarray(acceleration, dtype=np.float64))
    a = a[np.isfinite(a)]
    return float(np.median(a)) if a.size else 0.0


def noise_acceleration(signal: np.ndarray, window: int, polyorder: int = 3) -> float:
    """The standard deviation white tracking noise puts into the smoothed p''.

    The noise level sigma is estimated robustly from the residual of the
    Savitzky-Golay fit (1.4826 * its median absolute value, divided by
    sqrt(1 - c0) with c0 the filter's centre tap, since the fit absorbs part of the
    noise); the second-derivative filter passes it with gain ||c2|| (the norm of its
    taps).  Smooth signals leave almost no residual, so this is ~0 on clean data.
    ``window`` 0 (no smoothing) gives 0.
    """
    from scipy.signal import savgol_coeffs

    x = np.asarray(signal, dtype=np.float64)
    if window == 0:
        return 0.0
    window = min(window, len(x) if len(x) % 2 else len(x) - 1)
    polyorder = min(polyorder, window - 1)
    if window <= polyorder + 1:
        return 0.0
    resid = x - savgol_filter(x, window, polyorder, mode="interp")
    c0 = savgol_coeffs(window, polyorder)[window // 2]
    sigma = 1.4826 * np.median(np.abs(resid)) / np.sqrt(max(1.0 - c0, 1e-12))
    gain = np.linalg.norm(savgol_coeffs(window, polyorder, deriv=2))
    return float(sigma * gain)


#: in relative mode the threshold never drops below this many standard deviations of
#: the noise in p'' (so a component at rest does not open windows on its noise)
NOISE_FLOOR_SIGMAS = 4.0


def true_runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Inclusive ``(first, last)`` index pairs of the maximal runs of True in ``mask``."""
    edges = np.diff(np.concatenate([[0], np.asarray(mask).astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1).tolist(),
                    (np.flatnonzero(edges == -1) - 1).tolist()))


def find_windows(acceleration: np.ndarray, threshold: float, min_frames: int
                 ) -> list[tuple[int, int]]:
    """Maximal runs where |p''| > ``threshold`` lasting at least ``min_frames``.

    Returns inclusive ``(first, last)`` index pairs (docs/thesis.md item 14).
    """
    above = np.abs(np.asarray(acceleration)) > threshold
    return [(a, b) for a, b in true_runs(above) if b - a + 1 >= min_frames]


def split_at_turning_points(velocity: np.ndarray, first: int, last: int
                            ) -> list[tuple[int, int]]:
    """Split a window holding several turning points into one window per turning point.

    A burst right after a turning point (a flick of the beater) keeps |p''| high
    across both, and the thesis's maximal run would then hold two or three changes of
    direction; its one working interval, from the first tau to the window's end,
    would erase the others.  The window is cut halfway between consecutive sign
    changes of p', so each part is a case-1 window of its own (a refinement of
    docs/thesis.md items 14-15).  Returns inclusive ``(first, last)`` pairs covering the window.
    """
    v = velocity[first:last + 1]
    positive = v >= 0
    changes = np.flatnonzero(positive[1:] != positive[:-1]) + 0.5   # between samples
    if len(changes) < 2:
        return [(first, last)]
    cuts = [first + int(np.floor((c0 + c1) / 2)) for c0, c1 in zip(changes[:-1], changes[1:])]
    bounds = [first] + [c + 1 for c in cuts] + [last + 1]
    return [(lo, hi - 1) for lo, hi in zip(bounds[:-1], bounds[1:]) if hi - 1 >= lo]


def choose_tau(velocity: np.ndarray, jerk: np.ndarray, first: int, last: int
               ) -> tuple[int, int]:
    """The instant tau of a window and its case (docs/thesis.md item 15).

    Case 1 (p' changes sign inside the window, a turning point): tau = argmin |p'|
    over the frames either side of a sign change (a plain argmin over the window can
    land where a burst of speed is dying down, far from the turning point).
    Case 2 (it does not, a change of thrust): tau = argmax |p'''|, searched over all
    but the window's last frame (tau must leave a working interval); where a burst of
    thrust stops as abruptly as it started both ends of the window peak in |p'''|, and
    the earliest frame within 10% of the maximum is taken, since anticipation precedes
    the motion it announces.
    """
    v = velocity[first:last + 1]
    positive = v >= 0
    changes = np.flatnonzero(positive[1:] != positive[:-1])
    if changes.size:
        # argmin |p'| over the frames either side of a sign change: the turning point
        # itself, not a frame where a sudden burst happens to be slowing down
        candidates = np.unique(np.concatenate([changes, changes + 1]))
        return first + int(candidates[np.argmin(np.abs(v[candidates]))]), 1
    j = np.abs(jerk[first:max(last, first + 1)])
    near_max = np.flatnonzero(j >= 0.9 * j.max()) if j.size else [0]
    return first + int(near_max[0]), 2


def end_velocity(signal: np.ndarray, index: int) -> float:
    """Finite-difference velocity of the raw signal at ``index`` (per frame).

    Central difference inside the signal, one-sided at its ends; the slope the edit
    must match where it rejoins the original (L5, eq. 7.28).
    """
    x = np.asarray(signal, dtype=np.float64)
    if len(x) < 2:
        return 0.0
    if index <= 0:
        return float(x[1] - x[0])
    if index >= len(x) - 1:
        return float(x[-1] - x[-2])
    return float((x[index + 1] - x[index - 1]) / 2.0)


# ----------------------------------------------------------------------------- landmarks


def check_anticipation_params(pause: float, skew: float, catch_up: float) -> None:
    """Raise ParamError unless 0 <= pause <= skew <= catch_up <= 1 (docs/thesis.md item 16)."""
    if not (0.0 <= pause <= skew <= catch_up <= 1.0):
        raise ParamError(
            f"params must satisfy 0 <= pause <= skew <= catch_up <= 1 (fractions of the "
            f"working interval), got pause={pause!r}, skew={skew!r}, catch_up={catch_up!r}")


def anticipation_landmarks(tau: float, omega: float, value_at_tau: float,
                           value_at_end: float, accel_at_tau: float, pause: float,
                           skew: float, catch_up: float, emphasis: float,
                           max_recoil: float | None = None) -> np.ndarray:
    """The five landmarks ``(5, 2)`` rows ``(time, value)`` (docs/thesis.md item 16).

    The recoil at L3 goes against the acceleration at tau by E = emphasis*|p''(tau)|
    (the printed ``L3 = (s, E)`` and ``L2 = tau + omega/rho`` are corrected).
    ``max_recoil`` (a project addition, None for the thesis's uncapped rule) caps E at
    that fraction of how far the original moves over the working interval,
    |p(tau + omega) - p(tau)|: at a sudden flick |p''| is many times its usual size,
    and a recoil proportional to it would dwarf the motion it announces.
    """
    size = emphasis * abs(accel_at_tau)
    if max_recoil is not None:
        size = min(size, max_recoil * abs(value_at_end - value_at_tau))
    recoil = -np.sign(accel_at_tau) * size
    return np.array([[tau, value_at_tau],
                     [tau + pause * omega, value_at_tau],
                     [tau + skew * omega, value_at_tau + recoil],
                     [tau + catch_up * omega, value_at_tau],
                     [tau + omega, value_at_end]], dtype=np.float64)


def catmull_rom_slopes(times: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Non-uniform Catmull-Rom slopes (value per frame) at each point (docs/thesis.md item 17).

    Interior points: (y[i+1] - y[i-1]) / (t[i+1] - t[i-1]); end points, whose control
    point is doubled as in eq. 7.27: the one-sided difference.  These are exactly the
    slopes dy/dt of the uniform parametric spline of eq. 7.27 at its knots, but without
    its detours in time between them.  A span of zero duration gives slope 0.
    """
    t = np.asarray(times, dtype=np.float64)
    y = np.asarray(values, dtype=np.float64)
    n = len(t)
    out = np.zeros(n)
    for i in range(n):
        lo, hi = max(i - 1, 0), min(i + 1, n - 1)
        dt = t[hi] - t[lo]
        out[i] = (y[hi] - y[lo]) / dt if dt > 0 else 0.0
    return out


def anticipation_curve(landmarks: np.ndarray, velocity_at_end: float, times: np.ndarray,
                       spline: str = "monotone") -> np.ndarray:
    """The anticipated signal at ``times`` (frame indices in [L1.t, L5.t]).

    pi1 (eq. 7.26): the pause, linear L1 -> L2.  pi2 (eq. 7.27, matrix corrected):
    Catmull-Rom through L2, L3, L4.  pi3 (eq. 7.28): cubic Hermite L4 -> L5, slope at L4
    the Catmull-Rom end slope, at L5 ``velocity_at_end`` (the original's).

    ``spline="monotone"`` (default) builds pi2 as a function of time: a piecewise cubic
    Hermite whose knot slopes follow the non-uniform Catmull-Rom rule
    (:func:`catmull_rom_slopes`).  ``spline="literal"`` evaluates the printed uniform
    parametric form, segments [L2 L2 L3 L4] and [L2 L3 L4 L4], densely in c; where its
    time coordinate runs backwards (it does for uneven landmark spacing, e.g. the
    thesis's rho=0, s=0.8, r=0.9) the curve is read at the first parameter that reaches
    each time (the running maximum of t), then interpolated onto ``times``.
    """
    L = np.asarray(landmarks, dtype=np.float64)
    t = np.asarray(times, dtype=np.float64)
    (t1, y1), (t2, y2), (t3, y3), (t4, y4), (t5, y5) = L
    m2, m3, m4 = catmull_rom_slopes(L[1:4, 0], L[1:4, 1])
    out = np.full(t.shape, np.nan)

    # pi1: the pause (flat, since L1 and L2 share p(tau))
    seg = (t >= t1) & (t <= t2)
    out[seg] = y1 if t2 == t1 else y1 + (t[seg] - t1) / (t2 - t1) * (y2 - y1)

    # pi2: the recoil through L2, L3, L4
    if spline == "monotone":
        for (ta, ya, ma), (tb, yb, mb) in (((t2, y2, m2), (t3, y3, m3)),
                                           ((t3, y3, m3), (t4, y4, m4))):
            seg = (t > ta) & (t <= tb)
            if tb > ta and seg.any():
                out[seg] = hermite_segment(ta, tb, ya, yb, ma, mb, t[seg])
    elif spline == "literal":
        pts = literal_recoil_points(L)
        seg = (t > t2) & (t <= t4)
        if seg.any():
            tt = np.maximum.accumulate(pts[:, 0])
            keep = np.concatenate([[True], np.diff(tt) > 0])
            out[seg] = np.interp(t[seg], tt[keep], pts[keep, 1])
    else:
        raise ParamError(f"spline must be 'monotone' or 'literal', got {spline!r}")

    # pi3: catch up with the original, C1 at L5
    seg = (t > t4) & (t <= t5)
    if t5 > t4 and seg.any():
        out[seg] = hermite_segment(t4, t5, y4, y5, m4, velocity_at_end, t[seg])
    return out


def literal_recoil_points(landmarks: np.ndarray, samples: int = 400) -> np.ndarray:
    """Dense points ``(2*samples, 2)`` of eq. 7.27's uniform parametric Catmull-Rom.

    Two segments, [L2 L2 L3 L4] and [L2 L3 L4 L4] (end points doubled), with the
    corrected blending matrix; each point is ``(time, value)``.
    """
    L = np.asarray(landmarks, dtype=np.float64)
    c = np.linspace(0.0, 1.0, samples)
    first = blend(L[[1, 1, 2, 3]], CATMULL_ROM_MATRIX, c)
    second = blend(L[[1, 2, 3, 3]], CATMULL_ROM_MATRIX, c)
    return np.concatenate([first, second])


# ----------------------------------------------------------------------------- the catch-up


def sampled_join(edited: np.ndarray, original: np.ndarray, end: int) -> float:
    """How far the edit is from a seamless join at the last edited frame ``e = end - 1``,
    measured on the frames themselves (what a viewer sees), not on the curve:
    ``|q(e) - p(e)| + |(q(e) - q(e-1)) - (p(e) - p(e-1))|``, the step the edit still
    has to make onto the original plus the change of speed it makes doing it."""
    e = end - 1
    q, p = edited, original
    return float(abs(q[e] - p[e]) + abs((q[e] - q[e - 1]) - (p[e] - p[e - 1])))


def sampled_snap(edited: np.ndarray, original: np.ndarray, first: int, end: int) -> float:
    """The edit's largest speed over frames ``first..end`` (sampled: |q(n+1) - q(n)|)
    as a multiple of the original's largest speed there (inf if the original is still
    and the edit moves)."""
    q = np.abs(np.diff(edited[first:end + 1]))
    p = np.abs(np.diff(original[first:end + 1]))
    top = float(p.max()) if p.size else 0.0
    if top <= 1e-15:
        return 0.0 if (q.max() if q.size else 0.0) <= 1e-15 else np.inf
    return float(q.max() / top)


#: the recoil's timing scales tried, in order, when the catch-up has no room to be
#: gentle before the next event: the pause, recoil and release move towards tau
RECOIL_TIME_SCALES = (1.0, 0.75, 0.5, 0.35)


def fit_catch_up(piece: np.ndarray, marks: np.ndarray, tau: int, last: int, limit: int,
                 spline: str, min_catch_up: float, max_snap: float | None,
                 max_join: float, value_range: float):
    """Place the end of a working interval so that the catch-up L4 -> L5 is animation,
    not a cut (issue 12): the edit over frames ``tau..L5`` and its record.

    The anticipation itself (the landmarks L1-L4 of :func:`anticipation_landmarks`) is
    kept; the catch-up to the original is what gets room.  L5 is the first frame from
    the window's end ``last`` on, and no later than ``limit`` (the next working
    interval's tau, or the data's end), such that

    - the catch-up lasts at least ``min_catch_up`` frames (L5 - L4),
    - the edit is never faster than ``max_snap`` times the original's largest speed
      over the working interval (sampled; None: unbounded), and
    - the last edited frame joins the original: :func:`sampled_join` <= ``max_join``
      times the component's ``value_range``.

    So the working interval grows past the window where the original is already far
    from where the recoil left the edit.  A recoil too fast for ``max_snap`` is made
    shallower (its depth E scales the recoil's speeds).  If no L5 up to ``limit`` does
    it, the recoil is moved earlier (pause, recoil and release times scaled towards
    tau by :data:`RECOIL_TIME_SCALES`), leaving the catch-up more room.  Failing even
    that (two events a few frames apart, or the data's end right after) there is no
    edit that is not a pop: None, and the window is left alone.
    """
    marks = np.asarray(marks, dtype=np.float64)
    base = float(marks[0, 1])
    tolerance = max_join * value_range
    for scale in RECOIL_TIME_SCALES:
        L = marks.copy()
        L[1:4, 0] = tau + scale * (marks[1:4, 0] - tau)
        first_end = max(last, int(np.ceil(L[3, 0] + min_catch_up - 1e-9)))
        recoil_scale = 1.0
        for end in range(first_end, limit + 1):
            M = L.copy()
            M[4] = (end, piece[end])
            v5 = end_velocity(piece, end)
            frames = np.arange(tau, end + 1, dtype=np.float64)
            curve = anticipation_curve(M, v5, frames, spline)
            if max_snap is not None and recoil_scale == 1.0:
                # the recoil's own speed (frames up to L4) scales with its depth
                upto = int(np.floor(M[3, 0])) - tau
                fast = sampled_snap(curve[:upto + 1] if upto >= 1 else curve[:1],
                                    piece[tau:end + 1], 0, max(upto, 0))
                if fast > max_snap and np.isfinite(fast):
                    # shallower from here on: every later L5 starts from this L3
                    recoil_scale = max_snap / fast
                    L[2, 1] = M[2, 1] = base + recoil_scale * (L[2, 1] - base)
                    curve = anticipation_curve(M, v5, frames, spline)
            edited = piece.copy()
            edited[tau + 1:end] = curve[1:-1]
            join = sampled_join(edited, piece, end) if end - tau >= 2 else 0.0
            snap = sampled_snap(edited, piece, tau, end)
            ok_snap = max_snap is None or snap <= max_snap * (1 + 1e-9)
            info = {"landmarks": M, "v5": v5, "curve": curve, "end": end,
                    "join": join / value_range if value_range > 0 else 0.0,
                    "snap": snap, "time_scale": scale, "recoil_scale": recoil_scale}
            if ok_snap and join <= tolerance:
                return info
    return None


# ----------------------------------------------------------------------------- the filter


def finite_runs(signal: np.ndarray) -> list[tuple[int, int]]:
    """Inclusive ``(first, last)`` index pairs of the signal's runs of finite values."""
    return true_runs(np.isfinite(np.asarray(signal, dtype=np.float64)))


def anticipate_signal(signal: np.ndarray, *, accel_threshold: float = 0.5,
                      threshold_mode: str = "relative", min_frames: int = 3,
                      pause: float = 0.0, skew: float = 0.6, catch_up: float = 0.85,
                      emphasis: float = 8.0, max_recoil: float | None = 0.5,
                      smoothing: int = 7, spline: str = "monotone",
                      min_catch_up: float = 3.0, max_snap: float | None = 3.0,
                      max_join: float = 0.05
                      ) -> tuple[np.ndarray, dict[str, Any]]:
    """The anticipation filter of section 7.4.1 on one 1-D signal (docs/thesis.md items 14-17).

    Returns the edited signal (a new array; unchanged outside every working interval,
    bit for bit) and a JSON-able record ``{"scale", "threshold", "windows": [...]}``
    whose windows give, in frame indices of ``signal``: ``first``, ``last`` (the window),
    ``case`` (1 or 2), ``tau``, ``omega``, ``accel`` (p''(tau), smoothed), ``recoil``
    (signed, = L3 - L1), ``landmarks`` (five ``[time, value]``), ``slope_L4`` and
    ``slope_L5`` (per frame), and ``skipped`` (a reason) for a window left alone: one
    whose working interval is under 2 frames, one cut off by either end of the data
    (or by a NaN gap), whose true extent (so its case, tau and end) is unknown, or one
    with no room before the next event for a catch-up that is not a pop.

    ``accel_threshold`` is a fraction of :func:`acceleration_scale` (the median |p''|)
    when ``threshold_mode="relative"``, floored at NOISE_FLOOR_SIGMAS times
    :func:`noise_acceleration`, and in the signal's units per frame^2 when
    ``"absolute"``.  On a sinusoid the default 0.5 opens a window where |p''| exceeds
    35% of its peak: about 70 degrees of phase either side of each turning point.
    ``max_recoil`` caps E (see :func:`anticipation_landmarks`; None: uncapped, as
    printed).  ``smoothing`` is the Savitzky-Golay window (odd, or 0 for none).

    ``min_catch_up``, ``max_snap``, ``max_join``: how the edit rejoins the original
    (:func:`fit_catch_up`): the catch-up L4 -> L5 lasts at least ``min_catch_up``
    frames, the edit is never faster than ``max_snap`` times the original's largest
    speed over the working interval, and at the last edited frame it is within
    ``max_join`` of the component's range of joining (:func:`sampled_join`); the
    working interval grows past the window's end as far as that takes, up to the next
    working interval's tau.  Windows then also record ``window_last`` (where the window
    ended), ``join`` (as a fraction of the range), ``snap``, and ``time_scale`` /
    ``recoil_scale`` when the recoil had to come earlier or shallower; a window where
    even that leaves no room is left alone (``skipped``).
    """
    check_anticipation_params(pause, skew, catch_up)
    if threshold_mode not in ("relative", "absolute"):
        raise ParamError(f"threshold_mode must be 'relative' or 'absolute', "
                         f"got {threshold_mode!r}")
    if spline not in ("monotone", "literal"):
        raise ParamError(f"spline must be 'monotone' or 'literal', got {spline!r}")
    if smoothing != 0 and (smoothing < 5 or smoothing % 2 == 0):
        raise ParamError(f"smoothing must be an odd window of at least 5 frames "
                         f"(or 0 for none), got {smoothing!r}")
    raw = np.asarray(signal, dtype=np.float64)
    edited = raw.copy()

    # derivatives per finite run: NaN gaps split the signal (docs/thesis.md item 14)
    runs = [(a, b) for a, b in finite_runs(raw) if b - a + 1 >= 5]
    derivs = {}
    for a, b in runs:
        derivs[a] = smoothed_derivatives(raw[a:b + 1], smoothing)
    scale = acceleration_scale(np.concatenate([d[2] for d in derivs.values()])
                               if derivs else np.zeros(0))
    noise = max([0.0] + [noise_acceleration(raw[a:b + 1], smoothing) for a, b in runs])
    if threshold_mode == "relative":
        threshold = max(accel_threshold * scale, NOISE_FLOOR_SIGMAS * noise)
    else:
        threshold = accel_threshold
    record: dict[str, Any] = {"scale": scale, "noise": noise, "threshold": float(threshold),
                              "windows": []}
    size = max([1.0] + [float(np.abs(raw[a:b + 1]).max()) for a, b in runs])
    if threshold_mode == "relative" and scale <= 1e-12 * size:
        return edited, record          # a constant component: only round-off accelerates

    finite = raw[np.isfinite(raw)]
    value_range = float(np.ptp(finite)) if finite.size else 0.0
    for a, b in runs:
        _, d1, d2, d3 = derivs[a]
        piece = raw[a:b + 1]
        windows = []
        for first, last in find_windows(d2, threshold, min_frames):
            parts = split_at_turning_points(d1, first, last)
            windows += [(lo, hi, len(parts) > 1) for lo, hi in parts]
        taus = [choose_tau(d1, d3, first, last) for first, last, _ in windows]
        for k, (first, last, split) in enumerate(windows):
            tau, case = taus[k]
            omega = last - tau
            # the catch-up may grow up to the next event's tau (never into its edit),
            # and not into a window left alone for running off the data (its extent
            # is unknown), nor onto the data's last frame
            limit = len(piece) - 2
            if k + 1 < len(windows):
                nf, nl, _ = windows[k + 1]
                cut_off = nl == len(piece) - 1 or nf == 0
                limit = min(limit, nf if cut_off else taus[k + 1][0])
            win: dict[str, Any] = {"first": a + first, "last": a + last, "case": case,
                                   "tau": a + tau, "omega": int(omega),
                                   "accel": float(d2[tau])}
            if split:
                win["split"] = True
            if last == len(piece) - 1 or first == 0:
                # cut off by an end of the data (or a gap): the window's true extent,
                # its case and where the edit should rejoin are unknown
                win["skipped"] = "window cut off by the end of the data or a NaN gap"
            elif omega < 2:
                win["skipped"] = "working interval shorter than 2 frames"
            if "skipped" in win:
                record["windows"].append(win)
                continue
            marks = anticipation_landmarks(tau, omega, piece[tau], piece[last], d2[tau],
                                           pause, skew, catch_up, emphasis, max_recoil)
            fit = fit_catch_up(piece, marks, tau, last, max(limit, last), spline,
                               min_catch_up, max_snap, max_join, value_range)
            if fit is None:
                win["skipped"] = ("no room for a catch-up without a pop before the next "
                                  "event (min_catch_up, max_snap, max_join)")
                record["windows"].append(win)
                continue
            marks, v5, curve, end = fit["landmarks"], fit["v5"], fit["curve"], fit["end"]
            # the ends are the raw samples already; write only the frames strictly
            # inside so the original is kept bit for bit outside (tau, tau + omega)
            edited[a + tau + 1:a + end] = curve[1:-1]
            slopes = catmull_rom_slopes(marks[1:4, 0], marks[1:4, 1])
            win.update(omega=int(end - tau), window_last=a + last,
                       recoil=float(marks[2, 1] - marks[0, 1]),
                       landmarks=[[float(a + tm), float(v)] for tm, v in marks],
                       slope_L4=float(slopes[2]), slope_L5=float(v5),
                       join=float(fit["join"]), snap=float(fit["snap"]))
            for key in ("time_scale", "recoil_scale"):
                if fit[key] != 1.0:
                    win[key] = float(fit[key])
            record["windows"].append(win)
    return edited, record


# ----------------------------------------------------------------------------- the cartoon filter


def cartoon_filter_signal(signal: np.ndarray, amount: float = 1.0, sigma: float = 4.0
                          ) -> np.ndarray:
    """The cartoon animation filter (Wang, Drucker, Agrawala, Cohen, SIGGRAPH 2006).

    ``x* = x - A (x (*) LoG_sigma)`` with the scale-normalised Laplacian of Gaussian
    ``LoG_sigma = sigma^2 d^2 G_sigma / dt^2`` (sigma in frames), so ``amount`` A is
    unitless: a step of height H gets an anticipation dip and a follow-through
    overshoot of about 0.24 A H whatever sigma is.

    Edges: the signal is padded by odd reflection about its end samples
    (``2 x[0] - x[k]``, numpy's ``reflect_type="odd"``), which continues a motion
    at its end speed: a signal moving at constant speed at an end is left unchanged
    there, where even (mirror) padding would fake a bounce.  NaN gaps split the signal;
    each finite run is filtered on its own.
    """
    x = np.asarray(signal, dtype=np.float64)
    out = x.copy()
    if amount == 0.0 or sigma <= 0:
        return out
    kernel = laplacian_of_gaussian_kernel(sigma)
    pad = len(kernel) // 2
    for a, b in finite_runs(x):
        run = x[a:b + 1]
        if len(run) < 2:
            continue
        padded = np.pad(run, pad, mode="reflect", reflect_type="odd")
        log = np.convolve(padded, kernel, mode="valid")
        out[a:b + 1] = run - amount * log
    return out


def laplacian_of_gaussian_kernel(sigma: float, truncate: float = 4.0) -> np.ndarray:
    """The sampled, scale-normalised LoG ``sigma^2 G''_sigma`` over +-truncate*sigma.

    Sampling and truncation leave the taps' sum slightly off 0 (so a constant or a
    constant-speed signal would be changed); a multiple of the Gaussian is removed to
    make it exactly 0, and the kernel is scaled so that on a parabola it returns
    exactly sigma^2 times the second derivative (its second moment is 2 sigma^2).
    """
    half = int(np.ceil(truncate * sigma))
    i = np.arange(-half, half + 1, dtype=np.float64)
    g = np.exp(-0.5 * (i / sigma) ** 2)
    g /= g.sum()
    k = g * ((i / sigma) ** 2 - 1.0)             # sigma^2 G'' (up to the fixes below)
    k -= g * k.sum()                             # sum 0: constants pass unchanged
    k *= 2.0 * sigma ** 2 / (k @ i ** 2)         # exact on x = t^2 / 2 * ...
    return k


# ----------------------------------------------------------------------------- components


def resolve_components(poses: Poses, components, default: str = "angles"
                       ) -> list[str]:
    """Pose labels named by ``components`` (labels or feature names), in pose order.

    A feature name stands for its components other than the root's translation
    (phi, r): a root feature gives ``theta`` and ``s``, any other its ``theta``.
    ``None`` gives the default: ``"angles"`` every ``.theta`` label (docs/thesis.md item 11:
    phi and r are left out of filters), ``"no_translation"`` every label but the roots'
    phi and r.  An unknown name is a ParamError listing what exists.
    """
    labels = list(poses.labels)
    if components is None:
        if default == "angles":
            return [lab for lab in labels if lab.endswith(".theta")]
        return [lab for lab in labels if not lab.endswith((".phi", ".r"))]
    if isinstance(components, str):
        components = [components]
    if not isinstance(components, (list, tuple)):
        raise ParamError(f"components must be a list of pose labels or feature names, "
                         f"got {components!r}")
    chosen: set[str] = set()
    for name in components:
        if name in labels:
            chosen.add(name)
            continue
        own = [lab for lab in labels if lab.rsplit(".", 1)[0] == name
               and not lab.endswith((".phi", ".r"))]
        if not own:
            raise ParamError(f"components: unknown pose component or feature {name!r}; "
                             f"the poses have {', '.join(labels)}")
        chosen.update(own)
    return [lab for lab in labels if lab in chosen]


def _windows_in_frames(record: dict, frames: np.ndarray) -> dict:
    """Convert a record's frame indices into the poses' frame numbers (floats for
    landmark times, which fall between frames)."""
    idx = np.arange(len(frames), dtype=np.float64)
    fr = np.asarray(frames, dtype=np.float64)
    to_frame = lambda i: float(np.interp(i, idx, fr))  # noqa: E731
    out = {"scale": record["scale"], "noise": record["noise"],
           "threshold": record["threshold"], "windows": []}
    for w in record["windows"]:
        w = dict(w)
        for key in ("first", "last", "tau", "window_last"):
            if key in w:
                w[key] = int(frames[w[key]])
        if "landmarks" in w:
            w["landmarks"] = [[to_frame(t), v] for t, v in w["landmarks"]]
        out["windows"].append(w)
    return out


def anticipate_poses(poses: Poses, components=None, **options) -> Poses:
    """Apply :func:`anticipate_signal` to each chosen component of ``poses``.

    ``components`` as in :func:`resolve_components` (default: every angle, the roots'
    phi and r excluded, docs/thesis.md item 11).  The result's
    ``annotations["anticipation"][label]`` holds each component's record, windows and
    landmark times in the poses' frame numbers; records of components not filtered
    here are kept from the input.
    """
    labels = resolve_components(poses, components)
    values = unwrap_pose_angles(poses.values, poses.labels)
    notes = dict(poses.annotations.get("anticipation", {}))
    for lab in labels:
        i = poses.labels.index(lab)
        values[:, i], record = anticipate_signal(values[:, i], **options)
        notes[lab] = _windows_in_frames(record, poses.frames)
        notes[lab]["options"] = dict(options)
    annotations = dict(poses.annotations)
    annotations["anticipation"] = notes
    return poses.replace(values=values, annotations=annotations)


def cartoon_filter_poses(poses: Poses, components=None, amount: float = 1.0,
                         sigma: float = 4.0) -> Poses:
    """Apply :func:`cartoon_filter_signal` to each chosen component of ``poses``."""
    labels = resolve_components(poses, components)
    values = unwrap_pose_angles(poses.values, poses.labels)
    for lab in labels:
        i = poses.labels.index(lab)
        values[:, i] = cartoon_filter_signal(values[:, i], amount, sigma)
    return poses.replace(values=values)


# ----------------------------------------------------------------------------- nodes


def _odd_or_zero(value):
    if value != 0 and (value < 5 or value % 2 == 0):
        raise ValueError("must be an odd window of at least 5 frames, or 0 for none")


def _component_list(value):
    if value is not None and not (isinstance(value, list)
                                  and all(isinstance(v, str) for v in value)):
        raise ValueError("must be a list of pose labels or feature names")


#: the ``components`` param of the per-component pose filters (Anticipate, CartoonFilter)
COMPONENTS_PARAM = Param("components", "json", None, "pose labels or feature names to "
                         "filter (default: every angle; roots' phi and r left out)",
                         nullable=True, validate=_component_list)


class Anticipate(Node):
    """Add cartoon anticipation to pose components (thesis 7.4.1, docs/thesis.md items 14-17).

    Finds the windows of high acceleration of each component, picks tau (turning point,
    or sudden change of thrust), and replaces [tau, tau + omega] with a pause, a recoil
    against the acceleration and a catch-up that rejoins the original with C1
    continuity, given room to do it without a pop (min_catch_up, max_snap, max_join:
    the working interval grows past the window where the catch-up needs it).
    Windows, cases, tau and landmarks go into ``annotations["anticipation"]`` for
    PlotPoses.
    """

    version = 3
    inputs = (Input("poses", Poses, "pose vectors to anticipate"),)
    outputs = (Output("poses", Poses, "anticipated poses, windows and landmarks annotated"),)
    params = (
        COMPONENTS_PARAM,
        Param("accel_threshold", "float", 0.5, "|p''| above which a window opens: a "
              "fraction of the component's median |p''|, floored at 4 sigma of its "
              "noise (relative), or units per frame^2 (absolute)", min=0.0),
        Param("threshold_mode", "str", "relative", "how accel_threshold is read",
              choices=("relative", "absolute")),
        Param("min_frames", "int", 3, "shortest run of high acceleration that makes a "
              "window, frames", min=1),
        Param("pause", "float", 0.0, "rho: how long the motion freezes at tau (L2), as a "
              "fraction of the working interval; pause <= skew <= catch_up", min=0.0,
              max=1.0),
        Param("skew", "float", 0.6, "s: when the recoil is deepest (L3), as a fraction of "
              "the working interval; pause <= skew <= catch_up", min=0.0, max=1.0),
        Param("catch_up", "float", 0.85, "r: when the recoil is back at p(tau) (L4), as a "
              "fraction of the working interval; then it rejoins the original by its end",
              min=0.0, max=1.0),
        Param("emphasis", "float", 8.0, "epsilon: recoil depth E = emphasis*|p''(tau)|, in "
              "frames^2 (E is then in the component's units; 8 = as far as the motion's "
              "own acceleration carries it in 4 frames)", min=0.0),
        Param("max_recoil", "float", 0.5, "cap on E as a fraction of how far the "
              "original moves over the working interval (null: uncapped, as printed)",
              min=0.0, nullable=True),
        Param("smoothing", "int", 7, "Savitzky-Golay window for the derivatives, odd "
              "frames (0: none)", min=0, validate=_odd_or_zero),
        Param("spline", "str", "monotone", "recoil curve: monotone-in-time Catmull-Rom "
              "Hermite, or the printed uniform parametric form",
              choices=("monotone", "literal")),
        Param("min_catch_up", "float", 3.0, "shortest catch-up L4 -> L5, frames: the "
              "working interval grows past the window (up to the next event) to give it",
              min=0.0),
        Param("max_snap", "float", 3.0, "the edit's largest speed as a multiple of the "
              "original's largest speed over the working interval (null: unbounded)",
              min=0.0, nullable=True),
        Param("max_join", "float", 0.05, "at the last edited frame e, |q(e) - p(e)| + "
              "|(q(e) - q(e-1)) - (p(e) - p(e-1))| at most this fraction of the "
              "component's range: the catch-up lands on the original without a pop",
              min=0.0),
    )

    def compute(self, ctx, poses):
        p = dict(ctx.params)
        components = p.pop("components")
        try:
            return {"poses": anticipate_poses(poses, components, **p)}
        except NodegraphError as e:
            raise ctx.error(str(e)) from None


class CartoonFilter(Node):
    """The cartoon animation filter of Wang et al. (SIGGRAPH 2006) on pose components.

    x* = x - A (x convolved with a scale-normalised Laplacian of Gaussian over time):
    one knob that adds anticipation before and follow-through after every change of
    motion.  Ends are padded by odd reflection (a motion continues at its end speed).
    """

    version = 2
    inputs = (Input("poses", Poses, "pose vectors to filter"),)
    outputs = (Output("poses", Poses, "filtered poses"),)
    params = (
        COMPONENTS_PARAM,
        Param("amount", "float", 1.0, "A: strength (unitless; a step overshoots by "
              "about 0.24*A of its height)"),
        Param("sigma", "float", 4.0, "width of the Laplacian of Gaussian, frames",
              min=0.5),
    )

    def compute(self, ctx, poses):
        try:
            return {"poses": cartoon_filter_poses(poses, ctx.params["components"],
                                                  ctx.params["amount"],
                                                  ctx.params["sigma"])}
        except NodegraphError as e:
            raise ctx.error(str(e)) from None
