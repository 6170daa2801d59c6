"""A constructed scene for the render-path tests: textured rigid features over a
textured background, rendered exactly (the same anti-aliased coverage the renderer
uses), so any pose has an analytic ground truth."""

from __future__ import annotations

import numpy as np

from nodegraph.graph.types import FeatureRef, Frames, Image, Poses, Skeleton, Tracks, Tree
from nodegraph.nodes.pose import forward_kinematics, tree_transforms
from nodegraph.nodes.raster import coverage_in_box, polygon_bbox


def background(h, w):
    y, x = np.mgrid[0:h, 0:w] + 0.5
    return np.stack([0.2 + 0.1 * np.sin(x / 7.0), 0.25 + 0.1 * np.cos(y / 5.0),
                     0.3 + 0.05 * np.sin((x + y) / 9.0)], -1).astype(np.float32)


def texture(points, seed):
    """Colour of a feature at frame-1 points (..., 2): a smooth pattern per feature."""
    x, y = points[..., 0], points[..., 1]
    a = 0.5 + 0.1 * seed
    return np.stack([a + 0.25 * np.sin(x / 3.0 + seed), 0.6 + 0.2 * np.cos(y / 4.0 - seed),
                     0.4 + 0.2 * np.sin((x - y) / 5.0)], -1).astype(np.float32)


def render(h, w, transforms, refs, layers, seeds, bg=None):
    """One frame: ``transforms`` {f: (A, b)}, features painted in ``layers`` order."""
    img = background(h, w) if bg is None else bg.copy()
    for f in sorted(transforms, key=lambda f: layers[f]):
        A, b = transforms[f]
        poly = refs[f] @ A.T + b
        box = polygon_bbox(poly, (h, w), pad=1)
        if box is None:
            continue
        cov = coverage_in_box(poly, box)[..., None]
        ys, xs = np.mgrid[box.y0:box.y1, box.x0:box.x1] + 0.5
        pts = np.stack([xs, ys], -1)
        ref_pts = (pts - b) @ np.linalg.inv(A).T
        sub = img[box.slices]
        sub += cov * (texture(ref_pts, seeds[f]) - sub)
    return img


class Scene:
    """Features on a tree, poses per frame, the plate, tracks and skeleton."""

    def __init__(self, h, w, skeleton, labels, values, first=1001, seeds=None):
        self.h, self.w = h, w
        self.skeleton, self.labels = skeleton, tuple(labels)
        self.values = np.asarray(values, float)
        self.frames = first + np.arange(len(self.values))
        self.refs = {f: np.asarray(r.reference) for f, r in skeleton.features.items()}
        self.layers = {f: r.layer for f, r in skeleton.features.items()}
        self.seeds = seeds or {f: i for i, f in enumerate(self.refs)}
        self.poses = Poses(self.values, self.labels, skeleton, self.frames)
        tf = self.transforms(self.values)
        polys = forward_kinematics(skeleton, self.values, self.labels)
        self.tracks = Tracks(self.frames, (w, h), polys, self.layers)
        self._images = {int(n): self.render_row(tf, k) for k, n in enumerate(self.frames)}
        self.plate = Frames(self.frames, [(c, "float") for c in "RGBA"], (0, 0, w, h),
                            self._frame)

    def transforms(self, values):
        out = {}
        for tree in self.skeleton.trees:
            out.update(tree_transforms(self.skeleton, tree, np.atleast_2d(values), self.labels))
        return out

    def render_row(self, tf, k, bg=None):
        return render(self.h, self.w, {f: (A[k], b[k]) for f, (A, b) in tf.items()},
                      self.refs, self.layers, self.seeds, bg)

    def truth(self, values):
        """RGB (N, h, w, 3) of the scene at ``values`` (N, dims)."""
        tf = self.transforms(values)
        return np.stack([self.render_row(tf, k) for k in range(len(np.atleast_2d(values)))])

    def _frame(self, n):
        rgb = self._images[int(n)]
        return Image({"R": rgb[..., 0], "G": rgb[..., 1], "B": rgb[..., 2],
                      "A": np.ones(rgb.shape[:2], np.float32)})


def rect(x, y, w, h):
    return np.array([[x, y], [x + w, y], [x + w, y + h], [x, y + h]], float)


def one_box_scene(n=12, h=64, w=96):
    """One rigid box sliding right 3 px a frame."""
    sk = Skeleton([Tree("box")], {"box": FeatureRef(rect(10, 20, 16, 14), 1.0)}, 1001, (w, h))
    vals = np.stack([np.zeros(n), 3.0 * np.arange(n), np.zeros(n), np.ones(n)], 1)
    return Scene(h, w, sk, ("box.phi", "box.r", "box.theta", "box.s"), vals)


def psnr(a, b, mask=None):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    d = (a - b) ** 2
    if mask is not None:
        d = d[np.broadcast_to(mask[..., None] if d.ndim == mask.ndim + 1 else mask, d.shape)]
    mse = d.mean()
    return float("inf") if mse == 0 else float(10 * np.log10(1.0 / mse))



class RoughRotoWalker:
    """The walker with rough roto and exaggerated poses, and the truth to compare with.

    SyntheticScene's ``roto_error`` draws every part's polygon that many px outside its
    true outline (negative: inside), same vertices; the skeleton is the true one with
    those rough shapes as references (frame 1's polygons, as RecoverStructure would
    take them), so the poses are the true motion.  ``poses`` are exaggerated by
    ``factor``; ``truth`` is SyntheticScene rendering them; :meth:`touched` the
    pixels the edit touches.
    """

    def __init__(self, length, width, height, roto_error, factor=1.5, seed=0,
                 motion_blur=0.0):
        from dataclasses import replace

        from nodegraph.nodes.exaggerate import exaggerate_poses
        from nodegraph.nodes.synthetic import synthetic_scene
        sc = synthetic_scene("walker", length=length, width=width, height=height, seed=seed,
                             roto_error=roto_error, motion_blur=motion_blur)
        true_sk = sc["truth_skeleton"]
        self.tracks = sc["tracks"]
        rough_sk = replace(true_sk, features={
            f: FeatureRef(self.tracks.polygons[f][0], r.layer)
            for f, r in true_sk.features.items()})
        p = sc["truth_poses"]
        self.plate = sc["frames"]
        self.poses = exaggerate_poses(
            Poses(p.values, p.labels, rough_sk, p.frames, layers=p.layers), factor)
        truth_poses = Poses(self.poses.values, p.labels, true_sk, self.poses.frames,
                            layers=self.poses.layers)
        self.truth = synthetic_scene("walker", length=length, width=width, height=height,
                                     seed=seed, poses=truth_poses,
                                     motion_blur=motion_blur)["frames"]
        self._true_sk, self._true_poses, self.motion_blur = true_sk, p, float(motion_blur)
        self._coverage = {}
        self._before = forward_kinematics(true_sk, p.values, p.labels)
        self._after = forward_kinematics(true_sk, self.poses.values, p.labels)
        self.shape = (height, width)

    def coverage(self, k, samples=24):
        """The subject's true alpha (h, w) at row ``k`` of the plate: its parts' union
        coverage, averaged over ``samples`` instants of the shutter (the plate's
        ``motion_blur``) on the poses' spline, as SyntheticScene integrates it."""
        if (k, samples) not in self._coverage:
            self._coverage[k, samples] = self._shutter_coverage(k, samples)
        return self._coverage[k, samples]

    def edge_pixels(self, k) -> np.ndarray:
        """The subject's edge at row ``k`` (h, w) bool: its true alpha (:meth:`coverage`)
        strictly between 0.01 and 0.99."""
        true = self.coverage(k)
        return (true > 0.01) & (true < 0.99)

    def matte_edge_error(self, k, box, alpha) -> float:
        """Mean ``|alpha - true alpha|`` over the subject's edge pixels at row ``k``;
        ``alpha`` (h, w) over ``box`` (a raster BBox), 0 beyond it."""
        a = np.zeros(self.shape, np.float32)
        a[box.slices] = alpha
        return float(np.abs(a - self.coverage(k))[self.edge_pixels(k)].mean())

    def _shutter_coverage(self, k, samples):
        from nodegraph.nodes.raster import BBox
        from nodegraph.nodes.synthetic import PoseCurve, shutter_times
        h, w = self.shape
        full = BBox(0, 0, w, h)
        p, sk = self._true_poses, self._true_sk
        n = float(p.frames[k])
        if self.motion_blur > 0:
            curve = PoseCurve(p.frames, p.values, p.labels, [t.root for t in sk.trees])
            rows = curve(shutter_times(n, self.motion_blur, samples))
        else:
            rows = p.values[k][None]
        polys = forward_kinematics(sk, rows, p.labels)
        alpha = np.zeros((h, w), np.float64)
        for i in range(len(rows)):
            one = np.zeros((h, w), np.float64)
            for q in polys.values():
                one += coverage_in_box(q[i], full) * (1.0 - one)
            alpha += one
        return (alpha / len(rows)).astype(np.float32)

    def touched(self, k, grow=2):
        """Pixels the edit touches at row ``k``: covered by the subject's true outline
        before or after the edit, grown by ``grow`` px (bool)."""
        from nodegraph.nodes.raster import BBox
        from nodegraph.nodes.raster import polygons_mask
        polys = [p[k] for p in self._before.values()] + [p[k] for p in self._after.values()]
        h, w = self.shape
        return polygons_mask(polys, BBox(0, 0, w, h), grow) > 0
