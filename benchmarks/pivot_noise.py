"""Pivot accuracy under vertex noise: the thesis's Figure 7-2 experiment (7.2.5).

A limb (6 vertices, about 110 x 25 px) swings within 70 degrees (a smooth oscillation,
one period over the 100 frames) about a pivot 10 px from its end, on a body (5 vertices, about
140 x 90 px) that stays still; 100 frames, interval 25, every start (75 intervals).
Zero-mean Gaussian noise of std sigma is added to every vertex of both features, 50
trials per sigma in 0, 0.25, ..., 4 px.

Per method and sigma it prints the mean, median and RMS error (px), the bias (mean of
estimate - truth) with its 95% confidence interval, and the mean time per pair.  Then
the breakdown sigma of each method: the smallest sigma at which the trial pivots differ
significantly from the truth (Hotelling's one-sample T-squared at 95%, the 2-D form of
the thesis's t-test), and the smallest at which the mean error passes 1 px.  Last two
floors: the error of an oracle that knows everything except B's frame-1 pose, which it
sees only through B's own noisy frame-1 vertices (the best similarity fit of B's true
shape to them; methods that take B's frame 1 from B alone cannot beat it), and the
Cramér-Rao bound of the full model of both features (no unbiased estimator can beat it;
``maximum_likelihood`` gets there because A's frame-1 vertices also locate B's frame-1
pose through the pivot).

    python benchmarks/pivot_noise.py            # the full run (about a minute)
    python benchmarks/pivot_noise.py --quick    # 10 trials, 5 sigmas

Results of the full run (50 trials, seed 7), mean error in px:

    method               σ=0.5   σ=1    σ=2    breakdown σ: T² / mean err > 1 px
    joint_least_squares  0.258  0.492  1.170   3.5  / 2
    maximum_likelihood   0.259  0.491  1.153   none / 2
    affine_svd (alg 1)   0.446  0.860  2.366   0.75 / 1.25
    motion_field (alg 2) 0.472  1.227  5.451   1    / 1
    circle_hough (alg 3) 6.952  8.286  9.138   0.25 / 0.25
    bisector_hough (4)   0.937  2.654  7.133   0.25 / 0.75
    Cramér-Rao bound     0.252  0.503  1.006   (oracle B-only floor 0.353 0.715 1.413)

Tracker glitches (5% of the limb's frames off by 20-40 px, the default method; the
robust loss flags the glitch frames and leaves them out), mean error clean / glitched:
σ=0.5 0.267 / 0.268, σ=1 0.494 / 0.490, σ=2 1.042 / 1.028 px; every glitch frame but
5 of 750 flagged, no clean frame; the plain least-squares loss ("linear") gives 1.985,
1.996, 2.048 px (2-7x).

Algorithm 2 breaks down near σ = 1 and algorithms 3 and 4 at a quarter of that, as the
thesis found; algorithm 1 does not: it is as robust as 2 by the T² test (it fails it at
0.75 through a small steady bias, not spread) and more accurate by mean error, because
it fits a 4-parameter similarity between the samples where algorithm 2 fits a
6-parameter affine, whose fixed point has heavy-tailed errors (RMS >> mean from σ = 1).
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np
from scipy import stats

from nodegraph.nodes.pivots import METHODS, estimate_pivot

#: the limb in its own coordinates (x along it), pivot 10 px from its left end
LIMB = np.array([[0, -10], [50, -12.5], [110, -8], [110, 8], [50, 12.5], [0, 10]], float)
LIMB_PIVOT = np.array([10.0, 0.0])
#: the body, a pentagon about 140 x 90 px, in world pixels
BODY = np.array([[200, 150], [340, 150], [340, 210], [270, 240], [200, 210]], float)
#: the joint in world pixels (inside the body, near its right edge)
PIVOT = np.array([325.0, 185.0])


def limb_angles(frames: int = 100, amplitude_deg: float = 35.0, period: float = 100.0,
                base_deg: float = 60.0) -> np.ndarray:
    """The limb's angle per frame (radians): base + amplitude * sin(2 pi t / period)."""
    t = np.arange(frames)
    return np.radians(base_deg + amplitude_deg * np.sin(2 * np.pi * t / period))


def limb_scene(sigma: float, rng: np.random.Generator, frames: int = 100,
               amplitude_deg: float = 35.0, period: float = 100.0,
               base_deg: float = 60.0):
    """One noisy trial: ``(limb (frames, 6, 2), body (frames, 5, 2), truth pivot (2,))``.

    The limb's angle is base + amplitude * sin(2 pi t / period): within 2 x amplitude
    (70 degrees).  The body is still, so the truth in its frame-1 coordinates is the
    world pivot.
    """
    ang = limb_angles(frames, amplitude_deg, period, base_deg)
    c, s = np.cos(ang), np.sin(ang)
    local = LIMB - LIMB_PIVOT
    x = c[:, None] * local[None, :, 0] - s[:, None] * local[None, :, 1]
    y = s[:, None] * local[None, :, 0] + c[:, None] * local[None, :, 1]
    limb = np.stack([x, y], axis=-1) + PIVOT
    body = np.broadcast_to(BODY, (frames, *BODY.shape)).copy()
    limb = limb + rng.normal(0, sigma, limb.shape)
    body = body + rng.normal(0, sigma, body.shape)
    return limb, body, PIVOT.copy()


def add_glitches(limb: np.ndarray, rng: np.random.Generator, fraction: float = 0.05,
                 low: float = 20.0, high: float = 40.0):
    """Tracker glitches (issue 12 item 3): ``fraction`` of the frames of the limb,
    drawn at random (never frame 1, B's reference), displaced rigidly by ``low`` to
    ``high`` px in a random direction.  Returns ``(limb, glitched frame indices)``."""
    limb = limb.copy()
    k = max(1, int(round(fraction * len(limb))))
    idx = np.sort(rng.choice(np.arange(1, len(limb)), k, replace=False))
    ang, r = rng.uniform(0, 2 * np.pi, k), rng.uniform(low, high, k)
    limb[idx] += np.stack([r * np.cos(ang), r * np.sin(ang)], -1)[:, None, :]
    return limb, idx


def run_glitches(sigmas, trials: int, seed: int = 7, out=sys.stdout):
    """The default method with and without 5% glitch frames, robust and plain loss."""
    w = out.write
    w("tracker glitches: 5% of the limb's frames displaced by 20-40 px "
      f"({trials} trials per sigma; mean pivot error px)\n")
    w(f"{'loss':10s} {'sigma':>5s} {'clean':>8s} {'glitched':>9s} {'ratio':>6s} "
      f"{'glitch frames flagged':>22s} {'clean frames flagged':>21s}\n")
    for loss in ("soft_l1", "linear"):
        for sigma in sigmas:
            rng = np.random.default_rng([seed, 99, int(round(sigma * 1000))])
            clean, dirty, hit, false, n_glitch, n_clean = [], [], 0, 0, 0, 0
            for _ in range(trials):
                limb, body, truth = limb_scene(sigma, rng)
                bad, idx = add_glitches(limb, rng)
                clean.append(np.linalg.norm(estimate_pivot(limb, body, loss=loss).pivot - truth))
                est = estimate_pivot(bad, body, loss=loss)
                dirty.append(np.linalg.norm(est.pivot - truth))
                hit += len(set(est.outliers) & set(idx))
                false += len(set(est.outliers) - set(idx))
                n_glitch += len(idx)
                n_clean += len(limb) - len(idx)
            c, d = float(np.mean(clean)), float(np.mean(dirty))
            w(f"{loss:10s} {sigma:5.2f} {c:8.3f} {d:9.3f} {d / c if c else float('nan'):6.2f} "
              f"{hit:>11d}/{n_glitch:<10d} {false:>10d}/{n_clean:<10d}\n")
    w("\n")


def floor_error(sigma: float, rng: np.random.Generator) -> float:
    """Error of an oracle that only lacks B's frame-1 pose (seen through its noisy
    vertices): the truth mapped by the similarity fitting B's true shape to them."""
    noisy = BODY + rng.normal(0, sigma, BODY.shape)
    z = BODY[:, 0] + 1j * BODY[:, 1]
    w = noisy[:, 0] + 1j * noisy[:, 1]
    zc, wc = z - z.mean(), w - w.mean()
    alpha = np.vdot(zc, wc) / np.vdot(zc, zc)
    p = complex(*PIVOT)
    q = alpha * (p - z.mean()) + w.mean()
    return abs(q - p)


def cramer_rao_mean_error(sigma: float, frames: int = 100, samples: int = 200000) -> float:
    """Mean pivot error of an efficient unbiased estimator (the Cramér-Rao bound).

    The Fisher information of the full pair model (the one ``maximum_likelihood``
    fits, :func:`~nodegraph.nodes.pivots.fit_rigid_pair`: B's shape and similarity
    pose per frame, A's shape and angle per frame, the pivot) at the truth is
    J^T J / sigma^2; the pivot's block of its inverse is the smallest covariance any
    unbiased estimator can have.  Returns E|error| under that covariance (Monte Carlo
    over ``samples`` draws), which is proportional to sigma.
    """
    from nodegraph.nodes.pivots import _as_complex, _pair_model_terms

    limb, body, truth = limb_scene(0.0, np.random.default_rng(0), frames)
    ang = limb_angles(frames)
    w = np.exp(1j * ang[0]) * _as_complex(LIMB - LIMB_PIVOT)
    _, jl, jg = _pair_model_terms(_as_complex(limb), _as_complex(body), _as_complex(BODY),
                                  np.ones(frames, complex), np.zeros(frames, complex),
                                  complex(*truth), w, ang - ang[0])
    # the whole Jacobian: each frame's 5 local columns (block diagonal), then the
    # shared ones; the gauge (frame 0's pose and angle) fixed, so those columns go
    T, R, G = jg.shape
    J = np.zeros((T * R, 5 * T + G))
    for t in range(T):
        J[t * R:(t + 1) * R, 5 * t:5 * t + 5] = jl[t]
    J[:, 5 * T:] = jg.reshape(T * R, G)
    free = np.ones(5 * T + G, bool)
    free[:5] = False
    cov = np.linalg.inv(J[:, free].T @ J[:, free])
    o = 5 * T - 5 + 2 * len(BODY)                        # the pivot, after B's shape
    cov_p = cov[o:o + 2, o:o + 2]
    draws = np.random.default_rng(1).multivariate_normal(np.zeros(2), cov_p, samples)
    return float(sigma * np.linalg.norm(draws, axis=1).mean())


def hotelling_p_value(errors: np.ndarray) -> float:
    """One-sample Hotelling T-squared test of mean(errors) == 0 for (n, 2) errors."""
    n = len(errors)
    if n < 3:
        return float("nan")
    mean = errors.mean(axis=0)
    cov = np.cov(errors, rowvar=False)
    if not np.all(np.isfinite(cov)) or np.linalg.det(cov) <= 1e-300 * (1 + np.abs(cov).max()):
        # zero spread: any nonzero bias is "significant", none is not
        return 0.0 if np.linalg.norm(mean) > 1e-9 else 1.0
    t2 = n * mean @ np.linalg.solve(cov, mean)
    f = t2 * (n - 2) / (2 * (n - 1))
    return float(stats.f.sf(f, 2, n - 2))


def run(sigmas, trials: int, methods=METHODS, seed: int = 7, interval: int = 25):
    """Run the experiment; return {method: {sigma: dict of figures}}."""
    results = {m: {} for m in methods}
    floors = {}
    for sigma in sigmas:
        rng = np.random.default_rng([seed, int(round(sigma * 1000))])
        scenes = [limb_scene(sigma, rng) for _ in range(trials)]
        floors[sigma] = float(np.mean([floor_error(sigma, rng) for _ in range(2000)]))
        for m in methods:
            errs, secs, unreliable = [], [], 0
            for limb, body, truth in scenes:
                t0 = time.process_time()
                est = estimate_pivot(limb, body, m, interval=interval)
                secs.append(time.process_time() - t0)
                errs.append(est.pivot - truth)
                unreliable += not est.reliable
            errs = np.array(errs)
            dist = np.linalg.norm(errs, axis=1)
            bias = errs.mean(axis=0)
            half = (stats.t.ppf(0.975, trials - 1) * errs.std(axis=0, ddof=1)
                    / math.sqrt(trials)) if trials > 1 else np.full(2, np.nan)
            results[m][sigma] = dict(
                mean=float(dist.mean()), median=float(np.median(dist)),
                rms=float(np.sqrt(np.mean(dist ** 2))), bias=bias, ci=half,
                p=hotelling_p_value(errs), seconds=float(np.mean(secs)),
                unreliable=unreliable)
    return results, floors


def breakdown(per_sigma: dict) -> tuple[float | None, float | None]:
    """(smallest sigma with Hotelling p < 0.05, smallest with mean error > 1 px)."""
    sig = next((s for s in sorted(per_sigma) if s > 0 and per_sigma[s]["p"] < 0.05), None)
    err = next((s for s in sorted(per_sigma) if per_sigma[s]["mean"] > 1.0), None)
    return sig, err


def report(results, floors, out=sys.stdout):
    w = out.write
    w(f"{'method':20s} {'sigma':>5s} {'mean':>8s} {'median':>8s} {'rms':>8s} "
      f"{'bias x ± 95%':>16s} {'bias y ± 95%':>16s} {'T2 p':>7s} {'ms/pair':>8s}\n")
    for m, per in results.items():
        for s, r in per.items():
            bx = f"{r['bias'][0]:+.3f}±{r['ci'][0]:.3f}"
            by = f"{r['bias'][1]:+.3f}±{r['ci'][1]:.3f}"
            flag = f"  ({r['unreliable']} unreliable)" if r["unreliable"] else ""
            w(f"{m:20s} {s:5.2f} {r['mean']:8.3f} {r['median']:8.3f} {r['rms']:8.3f} "
              f"{bx:>16s} {by:>16s} {r['p']:7.3f} {1000 * r['seconds']:8.2f}{flag}\n")
        w("\n")
    w("floor (oracle lacking only B's frame-1 pose), mean error px:\n")
    w("  " + "  ".join(f"σ={s:g}: {f:.3f}" for s, f in floors.items()) + "\n")
    crb = cramer_rao_mean_error(1.0)
    w(f"Cramér-Rao bound of the full pair model: mean error {crb:.3f} σ px\n\n")
    if "motion_field" in results:
        w("mean error relative to motion_field (algorithm 2) and to the Cramér-Rao bound:\n")
        for m, per in results.items():
            cells = []
            for s in (0.5, 1.0, 2.0):
                if s in per:
                    r = per[s]["mean"]
                    cells.append(f"σ={s:g}: {r:.3f} px = {r / results['motion_field'][s]['mean']:.2f}"
                                 f" x alg2, {r / (crb * s):.2f} x CRB")
            w(f"  {m:20s} " + ";  ".join(cells) + "\n")
        w("\n")
    w(f"{'method':20s} {'breakdown σ (T², 95%)':>22s} {'breakdown σ (mean err > 1px)':>30s}\n")
    for m, per in results.items():
        sig, err = breakdown(per)
        fmt = lambda v: "none" if v is None else f"{v:g}"
        w(f"{m:20s} {fmt(sig):>22s} {fmt(err):>30s}\n")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="10 trials, sigmas 0, 0.5, 1, 2, 4")
    ap.add_argument("--trials", type=int, default=None)
    ap.add_argument("--methods", nargs="*", default=list(METHODS))
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args(argv)
    if args.quick:
        sigmas, trials = [0.0, 0.5, 1.0, 2.0, 4.0], 10
    else:
        sigmas, trials = [0.25 * i for i in range(17)], 50
    trials = args.trials or trials
    t0 = time.process_time()
    results, floors = run(sigmas, trials, args.methods, seed=args.seed)
    report(results, floors)
    print()
    run_glitches([s for s in (0.5, 1.0, 2.0) if s in sigmas or args.quick], trials,
                 seed=args.seed)
    print(f"\n{trials} trials per sigma; CPU {time.process_time() - t0:.1f} s")


if __name__ == "__main__":
    main()
