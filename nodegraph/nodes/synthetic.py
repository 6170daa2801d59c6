"""Synthetic scenes with exact ground truth: plates, tracks, skeleton and poses.

Four articulated subjects, rendered over a static textured background:

``metronome``    a body and a beater pivoting at its base; the beater swings with turning
                 points (the thesis's anticipation case 1, 7.4.1) and occasional sudden
                 bursts of speed (case 2).  Root: ``body`` (static).
``contraption``  a translating base carrying a chain of four slabs (the thesis's
                 CONTRAPTION rig, 7.2.5): base -> white -> red -> yellow -> pink,
                 smooth random operator-like motion.  Root: ``red`` (the chain's centre,
                 as the thesis reports and as RecoverStructure picks, docs/thesis.md item 10).
``walker``       a side-on walking figure of 12 parts with a real gait cycle (planted
                 feet, heel strike and toe-off roll, arm swing, head nod).  Root:
                 ``torso``.  It walks to the right, so its right side faces the camera:
                 ``_r`` limbs are near (drawn in front), ``_l`` limbs far (behind).
``random_tree``  a seeded random planar tree of ``parts`` features ``part00`` ...;
                 every joint sweeps more than 30 degrees and every pivot lies inside
                 both polygons of its joint.  Root: the tree's centre by the rule of
                 docs/thesis.md item 10 (fewest hops to the farthest leaf, ties to the part that
                 moves least, then name), so a recovered skeleton can match it; the
                 motion is generated from ``part00``.

How a scene is made: a *design* (rest polygons, joints and design pose values in the
pose conventions of :mod:`nodegraph.nodes.pose`, about its own rest shapes and design
root) is run through :func:`~nodegraph.nodes.pose.tree_transforms` to get every part's
rigid transform per frame; the whole motion is fitted into the image by one similarity
(scale and shift); then the truth is re-expressed in the project's conventions: frame 1
is the first frame, reference polygons are the frame-1 polygons, pivots are frame-1
pixels, all relative angles are 0 and the root's ``[phi, r, theta, s]`` is
``[phi, 0, 0, 1]`` at frame 1 (docs/thesis.md items 11-13; phi is undefined while r = 0: it
takes the first defined value, as FitPose does, or 0 for a root that never moves).  Tracks are then exactly
``forward_kinematics(truth_skeleton, truth_values, labels)`` plus optional vertex noise.

Each part carries a procedural texture (stripes, soft checker, rings, band-limited noise
or plaid of its own hue) defined in its frame-1 reference coordinates, so the texture
moves rigidly with the part: :func:`texture_rgb` evaluates it at any reference point,
which is what the tests compare rendered pixels against.  Rendering pre-samples each
texture once on a tile over the part's reference bounding box and warps the tile per
frame with ``cv2.warpAffine`` (bilinear), masked by exact anti-aliased coverage from
:mod:`nodegraph.nodes.raster`; parts are composited back to front by layer.  Frames
are rendered lazily, one at a time, on request.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from threading import Lock
from typing import Mapping

import cv2
import numpy as np

from ..graph.node import Input, Node, Output, Param
from ..graph.types import (Camera, FeatureRef, Frames, Image, Joint, Poses, Skeleton, Tracks,
                           Tree, hash_values)
from .pose import _rot as _rot_many   # (..., 2, 2) rotation matrices
from .pose import (forward_kinematics, pose_labels, reference_centroid, tree_transforms,
                   unwrap_finite)
from .matte import display_referred
from .raster import coverage_in_box, over, polygon_bbox

SCENES = ("metronome", "contraption", "walker", "random_tree")

#: frames per second stamped in the plate's metadata (the thesis's PAL footage: 25 fps,
#: "100 frames (4 seconds)", 7.2.5); the gait and the metronome tempo assume it.
FPS = 25.0

#: margin kept free around the whole motion when it is fitted into the image, as a
#: fraction of the image's width and height
VIEW_MARGIN = 0.06

# ============================================================================ smooth curves


def smootherstep(x):
    """Perlin's quintic ramp 6x^5 - 15x^4 + 10x^3 on [0, 1], clamped outside.

    Value 0 -> 1 with zero first and second derivatives at both ends, so pieces joined
    with it keep the motion C2 (the "smooth (C2-ish)" requirement of issue 3).
    """
    x = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
    return x * x * x * (x * (6.0 * x - 15.0) + 10.0)


def lift_bump(s, peak: float = 0.5):
    """A C2 bump on [0, 1] peaking (value 1) at ``peak``, zero outside.

    ``s^p (1-s)^q`` with p, q >= 3 (zero value, slope and curvature at both ends) and
    ``p / (p + q) = peak``; for ``peak = 0.5`` it is 64 s^3 (1-s)^3.
    """
    s = np.clip(np.asarray(s, dtype=np.float64), 0.0, 1.0)
    if peak <= 0.5:
        p, q = 3.0, 3.0 * (1.0 - peak) / peak
    else:
        p, q = 3.0 * peak / (1.0 - peak), 3.0
    top = peak ** p * (1.0 - peak) ** q
    return s ** p * (1.0 - s) ** q / top


@dataclass(frozen=True)
class SmoothSignal:
    """A smooth random signal: a sum of sinusoids ``sum a_k sin(2 pi f_k t + p_k)``.

    Frequencies are in cycles per frame.  Analytic, so it can be sampled at any time
    and is C-infinity; random parameters come from a seeded generator.
    """

    amplitudes: np.ndarray
    frequencies: np.ndarray
    phases: np.ndarray

    @staticmethod
    def random(rng: np.random.Generator, terms: int, cycles: tuple[float, float],
               amplitude: float, period_frames: float = 100.0) -> "SmoothSignal":
        """``terms`` sinusoids of ``cycles`` per ``period_frames`` with amplitudes
        falling with frequency (1/f, like hand motion), summing to ``amplitude``."""
        f = rng.uniform(cycles[0], cycles[1], terms) / period_frames
        a = 1.0 / np.maximum(f * period_frames, 0.25)
        a = amplitude * a / a.sum()
        p = rng.uniform(0.0, 2.0 * np.pi, terms)
        return SmoothSignal(a, f, p)

    def __call__(self, t) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)[..., None]
        return (self.amplitudes * np.sin(2.0 * np.pi * self.frequencies * t
                                         + self.phases)).sum(-1)


def ensure_range(signal: np.ndarray, min_range: float) -> np.ndarray:
    """Stretch ``signal`` about its mean if it sweeps less than ``min_range`` (a random
    signal can happen to barely move over a short sequence; a joint that does not turn
    has no findable pivot, 7.2)."""
    span = float(np.ptp(signal))
    if span >= min_range:
        return signal
    return signal.mean() + (signal - signal.mean()) * min_range / max(span, 1e-6)


def _rot(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def _angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Signed angle rotating direction(s) ``a`` onto ``b`` (pose.py's R convention)."""
    cross = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    dot = (a * b).sum(-1)
    return np.arctan2(cross, dot)


# ============================================================================ colour


def hsv_to_rgb(h: float, s: float, v: float) -> np.ndarray:
    """HSV (all in [0, 1]) to display-referred RGB."""
    h = (h % 1.0) * 6.0
    i = int(h) % 6
    f = h - int(h)
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    return np.array([(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i])


def srgb_to_linear(c):
    """The sRGB transfer curve, inverted: display values to linear light."""
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(x):
    """Linear light to sRGB display values (for PNG contact sheets), clipped to [0, 1]
    (:func:`.matte.display_referred` of the clipped values)."""
    return display_referred(np.clip(np.asarray(x, dtype=np.float32), 0.0, 1.0))


# ============================================================================ textures

TEXTURE_KINDS = ("stripes", "checker", "rings", "noise", "plaid")

#: sharpness of the soft checker's edges: tanh(gain * sin * sin); 2.5 keeps the pattern
#: band-limited enough that a bilinear warp of a 1-pixel tile stays within ~1% of it
CHECKER_GAIN = 2.5

#: number of plane waves summed for the band-limited "noise" texture
NOISE_WAVES = 6


@dataclass(frozen=True)
class TextureSpec:
    """A procedural texture in a part's frame-1 reference coordinates (pixels).

    The pattern value ``m`` in [0, 1] (see :func:`texture_rgb`) mixes ``color_a``
    (m = 0) and ``color_b`` (m = 1), linear RGB.  ``period`` is in pixels, ``angle`` the
    pattern's orientation, ``origin`` its centre (the part's reference centroid), and
    ``waves`` ``(NOISE_WAVES, 4)`` rows ``(kx, ky, phase, amplitude)`` for ``noise``.
    All patterns are band-limited (smooth), so a pre-sampled tile warps accurately and
    a re-texturing algorithm sees no aliasing.
    """

    kind: str
    color_a: np.ndarray
    color_b: np.ndarray
    period: float
    angle: float
    origin: np.ndarray
    waves: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))


def texture_value(spec: TextureSpec, points) -> np.ndarray:
    """Pattern value in [0, 1] of ``spec`` at reference ``points`` ``(..., 2)``."""
    p = np.asarray(points, dtype=np.float64) - spec.origin
    ca, sa = math.cos(spec.angle), math.sin(spec.angle)
    u = p[..., 0] * ca + p[..., 1] * sa
    v = -p[..., 0] * sa + p[..., 1] * ca
    w = 2.0 * np.pi / spec.period
    if spec.kind == "stripes":
        return 0.5 + 0.5 * np.sin(w * u)
    if spec.kind == "checker":
        return 0.5 + 0.5 * np.tanh(CHECKER_GAIN * np.sin(w * u) * np.sin(w * v)) \
            / math.tanh(CHECKER_GAIN)
    if spec.kind == "rings":
        return 0.5 + 0.5 * np.cos(w * np.hypot(u, v))
    if spec.kind == "plaid":
        return 0.5 + 0.25 * (np.sin(w * u) + np.sin(0.7 * w * v))
    if spec.kind == "noise":
        k = spec.waves
        acc = np.zeros(p.shape[:-1])
        for kx, ky, ph, amp in k:
            acc += amp * np.sin(kx * p[..., 0] + ky * p[..., 1] + ph)
        return 0.5 + 0.5 * acc / k[:, 3].sum()
    raise ValueError(f"unknown texture kind {spec.kind!r}")


def texture_rgb(spec: TextureSpec, points) -> np.ndarray:
    """Linear RGB ``(..., 3)`` of texture ``spec`` at reference ``points`` ``(..., 2)``."""
    m = texture_value(spec, points)[..., None]
    return spec.color_a + (spec.color_b - spec.color_a) * m


def make_texture(rng: np.random.Generator, kind: str, hue: float, origin, period: float,
                 shade: float = 1.0, saturation: float = 1.0) -> TextureSpec:
    """A texture of ``kind`` in two tones of ``hue``: a light saturated one and a darker
    one, scaled by ``shade`` (far-side limbs are shaded so depth reads); ``saturation``
    scales both tones' saturation (a "white" slab)."""
    light = srgb_to_linear(hsv_to_rgb(hue, 0.70 * saturation, 0.92)) * shade
    dark = srgb_to_linear(hsv_to_rgb(hue + 0.03, 0.85 * saturation, 0.45)) * shade
    waves = np.zeros((0, 4))
    if kind == "noise":
        k = 2.0 * np.pi / period * rng.uniform(0.6, 1.4, NOISE_WAVES)
        d = rng.uniform(0.0, np.pi, NOISE_WAVES)
        waves = np.stack([k * np.cos(d), k * np.sin(d),
                          rng.uniform(0.0, 2.0 * np.pi, NOISE_WAVES),
                          rng.uniform(0.5, 1.0, NOISE_WAVES)], -1)
    return TextureSpec(kind, light, dark, float(period), float(rng.uniform(0.0, np.pi)),
                       np.asarray(origin, dtype=np.float64), waves)


# ============================================================================ background


@dataclass(frozen=True)
class BackgroundSpec:
    """The static backdrop: a wall (vertical gradient, soft noise, faint panels) and,
    below ``ground_y`` pixels, a floor with boards.  Low saturation so the parts'
    hues stand out; deterministic from ``waves`` (rows ``(kx, ky, phase, amplitude)``)."""

    wall_top: np.ndarray
    wall_bottom: np.ndarray
    floor_near: np.ndarray
    floor_far: np.ndarray
    ground_y: float | None
    panel: float
    waves: np.ndarray


def make_background(rng: np.random.Generator, width: int, height: int,
                    ground_y: float | None) -> BackgroundSpec:
    """A seeded background for an image of ``width`` x ``height`` pixels."""
    hue = rng.uniform(0.0, 1.0)
    scale = height / 540.0  # pattern sizes follow the resolution
    k = 2.0 * np.pi / (rng.uniform(40.0, 140.0, 8) * scale)
    d = rng.uniform(0.0, np.pi, 8)
    waves = np.stack([k * np.cos(d), k * np.sin(d), rng.uniform(0, 2 * np.pi, 8),
                      rng.uniform(0.3, 1.0, 8)], -1)
    return BackgroundSpec(
        wall_top=srgb_to_linear(hsv_to_rgb(hue, 0.12, 0.78)),
        wall_bottom=srgb_to_linear(hsv_to_rgb(hue + 0.05, 0.18, 0.60)),
        floor_near=srgb_to_linear(hsv_to_rgb(hue + 0.45, 0.20, 0.42)),
        floor_far=srgb_to_linear(hsv_to_rgb(hue + 0.45, 0.16, 0.55)),
        ground_y=ground_y, panel=float(rng.uniform(90.0, 160.0) * scale), waves=waves)


def _wave_noise(waves: np.ndarray, width: int, height: int, origin=(0, 0)) -> np.ndarray:
    """Sum of plane waves ``(kx, ky, phase, amplitude)`` over pixel centres, normalised
    to [-1, 1], float32 ``(height, width)``; pixel (0, 0) of the result is the image's
    pixel ``origin`` (integers; negative reaches outside the image, for overscan).

    The waves are 40+ pixels long, so they are evaluated on a grid four times coarser
    and resized (bicubic): 16x fewer sines, the same smooth field to ~1e-3.
    """
    f = 4
    hs, ws = -(-height // f) + 2, -(-width // f) + 2
    y = ((np.arange(hs) - 0.5) * f + 0.5 + origin[1])[:, None]   # coarse sample centres,
    x = ((np.arange(ws) - 0.5) * f + 0.5 + origin[0])[None, :]   # one beyond each edge
    acc = np.zeros((hs, ws))
    for kx, ky, ph, amp in waves:
        acc += amp * np.sin(kx * x + ky * y + ph)
    acc = (acc / waves[:, 3].sum()).astype(np.float32)
    # map fine pixel centres onto the coarse grid: fine (j + 0.5) = coarse (j + 0.5)/f + 0.5
    M = np.array([[1.0 / f, 0.0, (0.5 / f + 0.5) - 0.5], [0.0, 1.0 / f, (0.5 / f + 0.5) - 0.5]])
    return cv2.warpAffine(acc, M, (width, height), flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REPLICATE)


def background_rgb(spec: BackgroundSpec, width: int, height: int, origin=(0, 0),
                   image_height: int | None = None) -> np.ndarray:
    """Render the background: float32 ``(height, width, 3)`` linear RGB.

    Pixel (0, 0) is the image's pixel ``origin`` (integers): a canvas larger than the
    image, reaching past its edges, shows the same wall and floor continued (what a
    moving camera sees).  ``image_height`` is the scene's own image height (default
    ``height``), which the wall's gradient and the floor's depth are laid out for.
    """
    ox, oy = int(origin[0]), int(origin[1])
    scene_h = height if image_height is None else int(image_height)
    y = (np.arange(height, dtype=np.float32) + (0.5 + oy))[:, None]
    x = (np.arange(width, dtype=np.float32) + (0.5 + ox))[None, :]
    noise = _wave_noise(spec.waves, width, height, (ox, oy))[..., None]
    ground = scene_h if spec.ground_y is None else spec.ground_y
    wall_t = np.clip(y / max(ground, 1.0), 0.0, 1.0)[..., None]             # (h, 1, 1)
    wall = (spec.wall_top + (spec.wall_bottom - spec.wall_top) * wall_t).astype(np.float32)
    # faint vertical panel seams on the wall (soft, a few pixels wide): depends on x only
    seam = np.exp(-0.5 * ((np.mod(x, spec.panel) - 0.5 * spec.panel) / (0.02 * spec.panel)) ** 2)
    out = wall * (1.0 - 0.12 * seam[..., None]).astype(np.float32) * (1.0 + 0.08 * noise)
    if spec.ground_y is not None:
        g = spec.ground_y
        rows = slice(min(max(int(np.floor(g)) - oy, 0), height), height)
        yf = y[rows]
        depth = np.clip((yf - g) / max(scene_h - g, 1.0), 0, 1)[..., None]
        floor = (spec.floor_far + (spec.floor_near - spec.floor_far) * depth).astype(np.float32)
        board = 0.5 + 0.5 * np.sin(2 * np.pi * (x + 0.35 * (yf - g)) / (0.6 * spec.panel))
        floor = floor * (1.0 + 0.10 * board[..., None] + 0.06 * noise[rows])
        # soft ground line: an anti-aliased ramp over one pixel
        a = np.clip(yf - g, 0.0, 1.0)[..., None]
        out[rows] = out[rows] + (floor - out[rows]) * a
    return np.ascontiguousarray(out, dtype=np.float32)


# ============================================================================ scene design


@dataclass(frozen=True)
class PartDesign:
    """One rigid part of a design: its rest polygon (design units), paint layer
    (larger = nearer), texture kind, hue and shade."""

    name: str
    polygon: np.ndarray
    layer: float
    texture: str
    hue: float
    shade: float = 1.0
    saturation: float = 1.0


@dataclass
class SceneDesign:
    """A scene before it is placed in the image.

    ``joints`` are ``(parent, child, rest_pivot)``; ``root`` is the design's root;
    ``values`` ``(frames, dims)`` are design poses in pose.py's conventions about the
    rest shapes (labels from :func:`design_skeleton`).  ``truth_root`` is the root the
    truth skeleton is expressed from.  ``ground_y`` (design units) puts a floor in the
    background at the ground line.
    """

    name: str
    parts: list[PartDesign]
    joints: list[tuple[str, str, np.ndarray]]
    root: str
    values: np.ndarray
    truth_root: str
    ground_y: float | None = None


def design_skeleton(design: SceneDesign) -> Skeleton:
    """The rest-pose skeleton of a design (its own root, rest shapes as references)."""
    feats = {p.name: FeatureRef(p.polygon, p.layer) for p in design.parts}
    joints = tuple(Joint(a, b, np.asarray(piv, dtype=np.float64)) for a, b, piv in design.joints)
    return Skeleton((Tree(design.root, joints),), feats)


def _rooted_joints(joints: list[tuple[str, str, np.ndarray]], root: str):
    """The same undirected tree re-oriented from ``root``: (parent, child, pivot)."""
    adj: dict[str, list[tuple[str, np.ndarray]]] = {}
    for a, b, p in joints:
        adj.setdefault(a, []).append((b, p))
        adj.setdefault(b, []).append((a, p))
    out, seen, stack = [], {root}, [root]
    while stack:
        f = stack.pop()
        for g, p in sorted(adj.get(f, []), key=lambda e: e[0]):
            if g not in seen:
                seen.add(g)
                out.append((f, g, p))
                stack.append(g)
    return out


def _unwrap_phi(t: np.ndarray) -> np.ndarray:
    """Polar angle of the root translations ``t`` ``(F, 2)``, unwrapped, held over the
    frames where it is undefined (r ~ 0): docs/thesis.md item 11 ("keep the previous phi")."""
    r = np.hypot(t[:, 0], t[:, 1])
    defined = r > 1e-9
    phi = np.zeros(len(t))
    if not defined.any():
        phi[np.isnan(r)] = np.nan
        return phi
    raw = np.unwrap(np.arctan2(t[defined, 1], t[defined, 0]))
    idx = np.nonzero(defined)[0]
    # each frame takes the last defined value before it; leading frames the first one
    pos = np.searchsorted(idx, np.arange(len(t)), side="right") - 1
    phi = raw[np.clip(pos, 0, len(idx) - 1)]
    phi[np.isnan(r)] = np.nan          # undefined, not held: the frame has no pose
    return phi


def transforms_to_values(skeleton: Skeleton, transforms: Mapping[str, tuple[np.ndarray, np.ndarray]],
                         labels) -> np.ndarray:
    """Pose values (eq. 7.25) of ``skeleton`` from each part's transform frame-1 -> frame.

    ``transforms[f] = (A (F, 2, 2), b (F, 2))`` must be similarity transforms with
    rotations consistent with the joints (a rigid articulated motion).  The root's LCAT
    about its reference centroid gives ``[phi, r, theta, s]`` (docs/thesis.md item 11); each
    child's relative angle is its rotation minus its parent's, unwrapped over time.
    """
    col = {lab: i for i, lab in enumerate(labels)}
    n = len(next(iter(transforms.values()))[0])
    values = np.zeros((n, len(labels)))
    # unwrapped over the frames where the part is posed: np.unwrap alone would turn
    # every frame after one NaN transform (a part missing from the poses) into NaN
    angle = {f: unwrap_finite(np.arctan2(A[:, 1, 0], A[:, 0, 0]))
             for f, (A, _) in transforms.items()}
    for tree in skeleton.trees:
        A, b = transforms[tree.root]
        c = reference_centroid(skeleton.features[tree.root].reference)
        t = np.einsum("fij,j->fi", A, c) + b - c
        values[:, col[f"{tree.root}.phi"]] = _unwrap_phi(t)
        values[:, col[f"{tree.root}.r"]] = np.hypot(t[:, 0], t[:, 1])
        values[:, col[f"{tree.root}.theta"]] = angle[tree.root]
        with np.errstate(invalid="ignore"):      # NaN frames stay NaN, quietly
            values[:, col[f"{tree.root}.s"]] = np.sqrt(np.abs(np.linalg.det(A)))
        for j in tree.joints:
            values[:, col[f"{j.child}.theta"]] = angle[j.child] - angle[j.parent]
    return values


@dataclass
class SceneModel:
    """A placed scene with its exact truth, ready to render.

    ``skeleton``/``labels``/``values`` are the truth (frame 1 = ``frames[0]``);
    ``textures`` are in each part's frame-1 reference coordinates; ``layers`` constant
    per part.  Tiles and the background are rendered once, on first use.
    """

    name: str
    image_size: tuple[int, int]
    frames: np.ndarray
    skeleton: Skeleton
    labels: tuple[str, ...]
    values: np.ndarray
    layers: dict[str, float]
    textures: dict[str, TextureSpec]
    background: BackgroundSpec
    identity: str = ""
    _cache: dict = field(default_factory=dict, repr=False)
    _lock: Lock = field(default_factory=Lock, repr=False)

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_cache"] = {}
        del state["_lock"]
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._lock = Lock()

    @property
    def features(self) -> list[str]:
        return list(self.skeleton.features)

    def constant_layers(self, n: int) -> dict[str, np.ndarray]:
        """Each part's layer repeated over ``n`` frames (per-frame layers of Tracks/Poses)."""
        return {f: np.full(n, self.layers[f]) for f in self.features}

    def background_image(self) -> np.ndarray:
        """The rendered background (cached), float32 ``(h, w, 4)`` RGBA, alpha 1: the
        canvas of :meth:`background_canvas` with no margin."""
        return self.background_canvas(0)

    def background_canvas(self, margin: int) -> np.ndarray:
        """The background over the image grown by ``margin`` pixels on every side
        (cached), float32 RGBA: canvas pixel (r, c) is image pixel (r - margin,
        c - margin).  What a moving camera can see of the set."""
        with self._lock:
            got = self._cache.get(("canvas", int(margin)))
            if got is None:
                w, h = self.image_size
                m = int(margin)
                got = np.ones((h + 2 * m, w + 2 * m, 4), np.float32)
                got[..., :3] = background_rgb(self.background, w + 2 * m, h + 2 * m,
                                              (-m, -m), image_height=h)
                got.setflags(write=False)
                self._cache[("canvas", m)] = got
            return got

    def texture_tile(self, part: str) -> tuple[np.ndarray, np.ndarray]:
        """``(tile, origin)``: the part's texture sampled at pixel centres over its
        reference bounding box plus a margin, RGBA float32 with alpha 1 (so frames are
        composited as contiguous RGBA); tile pixel ``(r, c)`` is the reference point
        ``origin + (c + 0.5, r + 0.5)``."""
        with self._lock:
            got = self._cache.get(("tile", part))
            if got is None:
                ref = self.skeleton.features[part].reference
                lo = np.floor(ref.min(0)) - TILE_MARGIN
                hi = np.ceil(ref.max(0)) + TILE_MARGIN
                xs = lo[0] + 0.5 + np.arange(int(hi[0] - lo[0]))
                ys = lo[1] + 0.5 + np.arange(int(hi[1] - lo[1]))
                pts = np.stack(np.meshgrid(xs, ys), -1)
                tile = np.ones(pts.shape[:2] + (4,), np.float32)
                tile[..., :3] = texture_rgb(self.textures[part], pts)
                got = self._cache[("tile", part)] = (tile, lo)
            return got


def _minor_extent(polygon: np.ndarray) -> float:
    """Width of a polygon across its principal (longest) axis: the part's thickness."""
    c = polygon - polygon.mean(0)
    _, _, vt = np.linalg.svd(c, full_matrices=False)
    return float(np.ptp(c @ vt[-1]))


#: pixels of texture kept around a part's reference box, so bilinear sampling at the
#: polygon's edge never reaches the tile's border
TILE_MARGIN = 3


#: ``SceneDesign.truth_root`` value asking for the tree's centre as the truth root
CENTRE_ROOT = "<centre>"


def centre_root(joints, polygons: Mapping[str, np.ndarray]) -> str:
    """The root rule of docs/thesis.md item 10: the feature minimising the longest hop count to
    a leaf (the tree's centre); ties to the one whose vertices move least from frame 1
    on average, then by name.  (Displacements are scale-free, so design units do.)"""
    import networkx as nx
    g = nx.Graph([(a, b) for a, b, _ in joints])
    centre = nx.center(g) if g.number_of_nodes() > 1 else list(polygons)[:1]

    def moved(f):
        p = polygons[f]
        return float(np.linalg.norm(p - p[0], axis=-1).mean())

    return min(centre, key=lambda f: (moved(f), f))


def place_design(design: SceneDesign, width: int, height: int, first_frame: int,
                 rng: np.random.Generator) -> SceneModel:
    """Fit a design's whole motion into the image and express its exact truth.

    One similarity (scale ``k``, shift ``o``) maps design units to pixels so that every
    polygon of every frame lies inside the image less :data:`VIEW_MARGIN`.  Rotations
    are unchanged by it, translations scale by ``k``.  Then the truth skeleton is built
    from frame 1 (docs/thesis.md items 11-13) with root ``design.truth_root`` and the truth pose
    values are read off the parts' transforms (:func:`transforms_to_values`).
    """
    dskel = design_skeleton(design)
    dlabels = pose_labels(dskel)
    tf = tree_transforms(dskel, dskel.trees[0], design.values, dlabels)
    polys = {p.name: np.einsum("fij,vj->fvi", tf[p.name][0], p.polygon) + tf[p.name][1][:, None]
             for p in design.parts}
    allpts = np.concatenate([q.reshape(-1, 2) for q in polys.values()])
    lo, hi = allpts.min(0), allpts.max(0)
    avail = np.array([width, height]) * (1.0 - 2.0 * VIEW_MARGIN)
    k = float(np.min(avail / np.maximum(hi - lo, 1e-9)))
    o = np.array([width, height]) / 2.0 - k * (lo + hi) / 2.0
    # x_rest' = k x_rest + o;  world' = A x_rest' + (k b + o - A o)  (A unchanged)
    world = {f: (A, k * b + o - np.einsum("fij,j->fi", A, o)) for f, (A, b) in tf.items()}
    ref = {p.name: world[p.name][0][0] @ (k * p.polygon + o).T + world[p.name][1][0][:, None]
           for p in design.parts}
    ref = {f: r.T for f, r in ref.items()}
    # transforms frame-1 -> frame t: M_t = W_t W_0^{-1}
    to_frame = {}
    for f, (A, b) in world.items():
        A0inv = np.linalg.inv(A[0])
        M = A @ A0inv
        to_frame[f] = (M, b - np.einsum("fij,j->fi", M, b[0]))
    truth_root = design.truth_root
    if truth_root == CENTRE_ROOT:
        truth_root = centre_root(design.joints, polys)
    joints = []
    for parent, child, piv in _rooted_joints(design.joints, truth_root):
        A, b = world[parent]
        joints.append(Joint(parent, child, A[0] @ (k * np.asarray(piv) + o) + b[0], quality=1.0))
    layers = {p.name: float(p.layer) for p in design.parts}
    feats = {p.name: FeatureRef(ref[p.name], layers[p.name]) for p in design.parts}
    frames = np.arange(first_frame, first_frame + len(design.values), dtype=np.int64)
    skel = Skeleton((Tree(truth_root, tuple(joints)),), feats, frame1=int(frames[0]),
                    image_size=(width, height))
    labels = tuple(pose_labels(skel))
    values = transforms_to_values(skel, to_frame, labels)
    # frame 1 is the identity by construction; clear the ~1e-16 round-off so that the
    # convention (all angles 0, r = 0, s = 1; docs/thesis.md item 11) holds exactly
    for i, lab in enumerate(labels):
        if not lab.endswith(".phi"):
            values[0, i] = 1.0 if lab.endswith(".s") else 0.0
    # textures live in frame-1 reference pixels; their period follows the part's size
    textures = {}
    for p in design.parts:
        period = max(MIN_TEXTURE_PERIOD, min(0.5 * _minor_extent(ref[p.name]), height / 12.0))
        textures[p.name] = make_texture(rng, p.texture, p.hue, reference_centroid(ref[p.name]),
                                        period, p.shade, p.saturation)
    ground = None if design.ground_y is None else float(k * design.ground_y + o[1])
    bg = make_background(rng, width, height, ground)
    return SceneModel(design.name, (width, height), frames, skel, labels, values, layers,
                      textures, bg)


#: the finest texture period in pixels: coarser than ~4 pixels per half-cycle keeps the
#: bilinear warp of the pre-sampled tile within ~2% of the analytic pattern
MIN_TEXTURE_PERIOD = 9.0


def design_values(skeleton: Skeleton, root_theta, root_t, root_s, relative: Mapping[str, np.ndarray]):
    """Design pose values ``(F, dims)`` in pose.py's labels for a one-tree skeleton.

    ``root_t`` ``(F, 2)`` is the root LCAT's translation about its rest centroid, given
    in polar form as eq. 7.25 wants; ``relative[child]`` the child's angle relative to
    its parent (0 = rest).
    """
    labels = pose_labels(skeleton)
    root = skeleton.trees[0].root
    root_t = np.asarray(root_t, dtype=np.float64)
    n = len(root_t)
    cols = {f"{root}.phi": np.arctan2(root_t[:, 1], root_t[:, 0]),
            f"{root}.r": np.hypot(root_t[:, 0], root_t[:, 1]),
            f"{root}.theta": np.broadcast_to(root_theta, (n,)),
            f"{root}.s": np.broadcast_to(root_s, (n,))}
    for child, a in relative.items():
        cols[f"{child}.theta"] = np.broadcast_to(a, (n,))
    return np.stack([cols[lab] for lab in labels], -1)


def _chamfered_rect(x0: float, x1: float, y0: float, y1: float, chamfer: float,
                    corners: tuple[int, ...]) -> np.ndarray:
    """A rectangle ``[x0, x1] x [y0, y1]`` with the listed corners (0..3, clockwise
    from top-left in image coordinates) cut at 45 degrees: 4 to 8 vertices."""
    pts = []
    box = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
    for i, (x, y) in enumerate(box):
        if i not in corners:
            pts.append((x, y))
            continue
        px, py = box[i - 1]
        nx, ny = box[(i + 1) % 4]
        for (ax, ay) in ((px, py), (nx, ny)):
            d = math.hypot(ax - x, ay - y)
            pts.append((x + (ax - x) * chamfer / d, y + (ay - y) * chamfer / d))
        # keep clockwise order: the point toward the previous corner comes first
    return np.array(pts)


def _limb_polygon(top, length: float, w0: float, w1: float, cap0: float, cap1: float,
                  hand: float = 0.0) -> np.ndarray:
    """A tapered capsule hanging down (+y) from joint ``top``: width ``w0`` at the
    joint, ``w1`` at ``length``, rounded ends reaching ``cap0`` above and ``cap1`` below
    (so both joints lie well inside it); ``hand`` widens the far end (a hand or fist).
    8 vertices, 10 with a hand."""
    x, y = float(top[0]), float(top[1])
    h0, h1 = w0 / 2, w1 / 2
    right = [(h0 * 0.75, -cap0 * 0.8), (h0, 0.0), (h1, length)]
    left = [(-h1, length), (-h0, 0.0), (-h0 * 0.75, -cap0 * 0.8)]
    bottom = [(h1 * 0.6, length + cap1)]
    if hand > 0:
        bottom = [(h1 + hand * 0.5, length + cap1 * 0.4), (h1 * 0.5, length + cap1),
                  (-h1 * 0.6, length + cap1 * 0.9)]
    pts = [(0.0, -cap0)] + right + bottom + [(-h1 * 0.6, length + cap1)] * (hand <= 0) + left
    return np.array(pts) + (x, y)


# ---------------------------------------------------------------------------- metronome


@dataclass(frozen=True)
class MetronomeMotion:
    """Beater motion: ``angle(t) = A(t) sin(phase(t))`` (from vertical).

    A full swing cycle (two ticks) of 30-42 frames is 71-100 beats per minute at 25 fps,
    the range of a real metronome; it gives about three cycles in the thesis's 100
    frames, each with two turning points (anticipation case 1).  Bursts are sudden
    phase jumps (a flick): the phase gains ``burst_phase`` within ``burst_frames``,
    several times the normal speed, giving high-acceleration windows that are not
    turning points (case 2).
    """

    period_frames: tuple[float, float] = (30.0, 42.0)
    amplitude_deg: tuple[float, float] = (28.0, 40.0)
    amplitude_wobble: float = 0.15        # slow relative change of the swing's amplitude
    burst_every_frames: float = 60.0       # on average one burst per this many frames
    burst_phase: tuple[float, float] = (0.6 * np.pi, 1.0 * np.pi)
    burst_frames: tuple[float, float] = (4.0, 7.0)


def metronome_angle(t, rng: np.random.Generator, length: int,
                    motion: MetronomeMotion = MetronomeMotion()):
    """The beater's angle from vertical over frame offsets ``t``."""
    t = np.asarray(t, dtype=np.float64)
    period = rng.uniform(*motion.period_frames)
    amp = np.deg2rad(rng.uniform(*motion.amplitude_deg))
    phase0 = rng.uniform(0.0, 2.0 * np.pi)
    wobble_phase = rng.uniform(0.0, 2.0 * np.pi)
    n_bursts = max(1, int(round(length / motion.burst_every_frames)))
    # burst starts spread over the middle of the sequence, one per equal slot, jittered
    # (a slot shorter than a burst, in a scene of under 10 frames, starts at its start)
    slots = np.linspace(0.15 * length, 0.85 * length, n_bursts + 1)
    starts = np.array([rng.uniform(a, max(a, b - motion.burst_frames[1]))
                       for a, b in zip(slots[:-1], slots[1:])])
    jumps = rng.uniform(*motion.burst_phase, n_bursts)
    widths = rng.uniform(*motion.burst_frames, n_bursts)
    phase = 2.0 * np.pi * t / period + phase0
    for s0, j, w in zip(starts, jumps, widths):
        phase = phase + j * smootherstep((t - s0) / w)
    a = amp * (1.0 + motion.amplitude_wobble * np.sin(2 * np.pi * t / (3.1 * period)
                                                       + wobble_phase))
    return a * np.sin(phase)


def metronome_design(length: int, rng: np.random.Generator) -> SceneDesign:
    """A pyramid metronome (``body``, static root) and its ``beater`` pivoting near the
    base.  Design units: the body is 0.92 tall, standing on y = 0 (y down)."""
    body = np.array([(-0.28, 0.0), (0.28, 0.0), (0.28, -0.07), (0.09, -0.92),
                     (-0.09, -0.92), (-0.28, -0.07)])
    pivot = np.array([0.0, -0.14])
    beater = np.array([(-0.02, -0.10), (0.02, -0.10), (0.015, -0.58), (0.055, -0.60),
                       (0.055, -0.69), (0.015, -0.71), (0.012, -0.98), (-0.012, -0.98),
                       (-0.015, -0.71), (-0.055, -0.69), (-0.055, -0.60), (-0.015, -0.58)])
    hue = rng.uniform(0.0, 1.0)
    parts = [PartDesign("body", body, 0.0, "plaid", hue),
             PartDesign("beater", beater, 1.0, "stripes", hue + 0.5)]
    design = SceneDesign("metronome", parts, [("body", "beater", pivot)], "body",
                         np.zeros((length, 0)), "body", ground_y=0.0)
    angle = metronome_angle(np.arange(length), rng, length)
    skel = design_skeleton(design)
    design.values = design_values(skel, 0.0, np.zeros((length, 2)), 1.0, {"beater": angle})
    return design


# ---------------------------------------------------------------------------- contraption


@dataclass(frozen=True)
class ContraptionMotion:
    """A hand-operated rig: a sliding base, slabs turned by hand.

    Every signal is a sum of a few sinusoids with 1/f amplitudes (smooth, wandering,
    like an operator's hand).  Frequencies are in cycles per 100 frames (4 s).
    """

    base_travel: float = 0.45                 # slide amplitude, design units (base 1.6 long)
    base_cycles: tuple[float, float] = (0.4, 1.4)
    first_joint_deg: float = 35.0             # the slab on the base turns less
    joint_deg: float = 65.0
    joint_cycles: tuple[float, float] = (0.6, 2.4)
    rest_fold_deg: float = 35.0               # random mean bend per joint, so the rig is not straight
    min_range_deg: float = 30.0               # every joint sweeps at least this (pivots findable)
    terms: int = 3


#: the slabs of the chain from the base up: name, length, width, chamfered corners,
#: paint layer (occlusions: yellow under red, pink on top), hue and saturation that
#: match the name
CONTRAPTION_SLABS = (("white", 0.70, 0.16, (), 1.0, 0.60, 0.12),
                     ("red", 0.60, 0.14, (0, 1), 3.0, 0.99, 1.0),
                     ("yellow", 0.52, 0.13, (0, 1, 2, 3), 2.0, 0.14, 1.0),
                     ("pink", 0.46, 0.12, (1,), 4.0, 0.92, 0.45))

#: how far each slab reaches past its pivots (design units): keeps every pivot well
#: inside both slabs of its joint
SLAB_OVERHANG = 0.07


def contraption_design(length: int, rng: np.random.Generator,
                       motion: ContraptionMotion = ContraptionMotion()) -> SceneDesign:
    """The CONTRAPTION rig: base -> white -> red -> yellow -> pink (truth root ``red``)."""
    base = _chamfered_rect(-0.8, 0.8, -0.16, 0.0, 0.05, (0, 1))
    # a dark blue-grey base; the slabs' hues follow their names
    parts = [PartDesign("base", base, 0.0, "stripes", 0.6, 0.75, 0.35)]
    joints = []
    pivot = np.array([0.0, -0.09])
    parent = "base"
    kinds = ("checker", "noise", "rings", "plaid")
    for i, (name, ln, wd, corners, layer, hue, sat) in enumerate(CONTRAPTION_SLABS):
        e = SLAB_OVERHANG
        poly = _chamfered_rect(pivot[0] - wd / 2, pivot[0] + wd / 2, pivot[1] - ln + e,
                               pivot[1] + e, 0.35 * wd, corners)
        parts.append(PartDesign(name, poly, layer, kinds[i], hue + rng.uniform(-0.02, 0.02),
                                saturation=sat))
        joints.append((parent, name, pivot.copy()))
        parent = name
        pivot = pivot + (0.0, -(ln - 2 * e))
    t = np.arange(length)
    travel = SmoothSignal.random(rng, motion.terms, motion.base_cycles, motion.base_travel)
    rel = {}
    for i, (name, *_rest) in enumerate(CONTRAPTION_SLABS):
        amp = np.deg2rad(motion.first_joint_deg if i == 0 else motion.joint_deg)
        sig = SmoothSignal.random(rng, motion.terms, motion.joint_cycles, amp)
        fold = np.deg2rad(rng.uniform(-motion.rest_fold_deg, motion.rest_fold_deg))
        rel[name] = fold + ensure_range(sig(t), np.deg2rad(motion.min_range_deg))
    design = SceneDesign("contraption", parts, joints, "base", np.zeros((length, 0)), "red",
                         ground_y=0.0)
    tr = np.stack([travel(t), np.zeros(length)], -1)
    design.values = design_values(design_skeleton(design), 0.0, tr, 1.0, rel)
    return design


# ---------------------------------------------------------------------------- walker


@dataclass(frozen=True)
class WalkerBody:
    """Segment sizes as fractions of standing height (rounded from Winter's
    anthropometric table: thigh 0.245, shank 0.246, foot 0.152, upper arm 0.186,
    forearm 0.146 + hand 0.108, ankle 0.039 above the sole)."""

    thigh: float = 0.245
    shin: float = 0.246
    ankle_height: float = 0.039
    heel: float = 0.040            # ankle to back of heel, along the sole
    toe: float = 0.112             # ankle to toe tip, along the sole
    upper_arm: float = 0.186
    forearm: float = 0.17          # elbow to knuckles (the hand is a fist-like end)
    hip_to_shoulder: float = 0.29
    hip_width: float = 0.10        # between the hip joint centres
    shoulder_width: float = 0.20   # between the shoulder joint centres
    # the pelvis and chest are turned this much toward the camera, so the far hip and
    # shoulder show ahead of the near ones by width * sin(turn) (side-on they coincide)
    turn_deg: float = 15.0
    # the camera sits a little above hip height: far joints show slightly higher
    far_rise: float = 0.006


@dataclass(frozen=True)
class WalkerGait:
    """A normal walking gait (phases as fractions of a stride, heel strike at 0).

    Stance 62% (toe-off), foot flat at 10%, heel-off at 40%: textbook values.  A stride
    of 27-31 frames at 25 fps is 1.1-1.2 s; its length is 0.70-0.80 of the height
    (~1.3 m for 1.75 m).  The hip-ankle distance never exceeds ``knee_reach`` of the
    leg's length, so the knee never locks straight (the IK angle would lose smoothness
    there) and the knee joint always rotates.
    """

    cycle_frames: tuple[float, float] = (27.0, 31.0)
    stride: tuple[float, float] = (0.70, 0.80)
    foot_flat: float = 0.10
    heel_off: float = 0.40
    toe_off: float = 0.62
    mid_stance: float = 0.25       # the stance ankle passes under its hip here
    heel_strike_deg: float = 16.0  # toe up at heel strike
    toe_off_deg: float = 50.0      # toe down at toe-off (the heel is well up by then)
    swing_lift: float = 0.035      # ankle lift in swing (/height) for toe clearance
    lift_peak: float = 0.35        # the lift peaks early in swing (knee flexion peaks there)
    bob: float = 0.012             # pelvis bob amplitude (/height), high at mid stance
    knee_reach: float = 0.985
    lean_deg: float = 5.0          # forward lean of the torso
    lean_wobble_deg: float = 2.0   # at step frequency
    arm_swing_deg: tuple[float, float] = (22.0, 30.0)
    arm_back_deg: float = 4.0      # arms hang slightly behind
    arm_lag: float = 0.05          # the arm swing lags the opposite leg
    elbow_deg: float = 12.0        # least elbow flexion
    elbow_range_deg: tuple[float, float] = (25.0, 35.0)
    nod_deg: tuple[float, float] = (8.0, 11.0)    # head nod, at step frequency
    head_drift_deg: float = 6.0    # and a slow look up/down over ~2.7 strides
    # The whole walk is fitted into the frame; past this many strides a long take
    # shows a slower walk instead of an ever smaller walker (whose hips and shoulders
    # would end up closer together than the tracking noise).
    max_strides: float = 3.75     # 100 frames (27-31 per stride) are never slowed


def _foot_angle(p, g: WalkerGait):
    """Toe-up foot angle (radians) over the stride phase ``p`` in [0, 1): heel strike
    (toe up) -> flat -> roll onto the toe -> toe-off (toe down) -> swing back to toe up;
    smootherstep pieces, so C2 with flat stance."""
    hs, to = np.deg2rad(g.heel_strike_deg), np.deg2rad(g.toe_off_deg)
    a = np.zeros_like(p)
    m = p < g.foot_flat
    a[m] = hs * (1.0 - smootherstep(p[m] / g.foot_flat))
    m = (p >= g.heel_off) & (p < g.toe_off)
    a[m] = -to * smootherstep((p[m] - g.heel_off) / (g.toe_off - g.heel_off))
    m = p >= g.toe_off
    a[m] = -to + (hs + to) * smootherstep((p[m] - g.toe_off) / (1.0 - g.toe_off))
    return a


def foot_motion(phase, heel_x0: float, stride: float, body: WalkerBody, g: WalkerGait):
    """Ankle positions ``(F, 2)`` and foot rotations (image convention) of one foot.

    ``phase`` is the foot's continuous stride phase (heel strike at integers); its heel
    touches down at ``heel_x0 + k * stride`` on the ground y = 0 (y down).  In stance the
    foot rolls about its heel, lies flat, then rolls about its toe, the contact point
    planted; in swing the ankle travels to the next heel strike on a smootherstep with a
    C2 lift bump.
    """
    phase = np.asarray(phase, dtype=np.float64)
    k = np.floor(phase)
    p = phase - k
    a = _foot_angle(p, g)
    rot = -a                       # toe up is an anticlockwise turn on screen: negative
    heel = np.array([-body.heel, body.ankle_height])    # contact points from the ankle
    toe = np.array([body.toe, body.ankle_height])
    heel_w = np.stack([heel_x0 + k * stride, np.zeros_like(k)], -1)
    toe_w = heel_w + (toe[0] - heel[0], 0.0)
    R = _rot_many(rot)
    ankle = np.where((p < g.heel_off)[:, None], heel_w - R @ heel, toe_w - R @ toe)
    swing = p >= g.toe_off
    if swing.any():
        s = (p[swing] - g.toe_off) / (1.0 - g.toe_off)
        a_off = toe_w[swing] - _rot(np.deg2rad(g.toe_off_deg)) @ toe
        a_hs = heel_w[swing] + (stride, 0.0) - _rot(-np.deg2rad(g.heel_strike_deg)) @ heel
        pos = a_off + (a_hs - a_off) * smootherstep(s)[:, None]
        pos[:, 1] -= g.swing_lift * lift_bump(s, g.lift_peak)
        ankle[swing] = pos
    return ankle, rot


def two_link_knee(hip: np.ndarray, ankle: np.ndarray, l1: float, l2: float) -> np.ndarray:
    """Knee positions of a two-link leg (planar IK), the knee bending forward (+x)."""
    d = ankle - hip
    dist = np.linalg.norm(d, axis=-1)
    if np.any(dist >= l1 + l2) or np.any(dist <= abs(l1 - l2)):
        raise ValueError("walker: a foot is out of the leg's reach")
    cos_b = (l1 ** 2 + dist ** 2 - l2 ** 2) / (2.0 * l1 * dist)
    beta = np.arccos(np.clip(cos_b, -1.0, 1.0))
    u = d / dist[:, None]
    # rotating the hip->ankle direction (pointing down) by -beta swings the knee forward
    return hip + l1 * np.einsum("fij,fj->fi", _rot_many(-beta), u)


def walker_design(length: int, rng: np.random.Generator, body: WalkerBody = WalkerBody(),
                  gait: WalkerGait = WalkerGait()) -> SceneDesign:
    """A side-on walker, 12 parts, walking right; design units: standing height 1,
    ground at y = 0 (y down).  Near side ``_r``, far side ``_l``; root ``torso``.

    The pelvis moves at constant speed with a small bob; each ankle follows
    :func:`foot_motion` and two-link IK places the knee; arms swing opposite to the
    legs, elbows flex more on the forward swing, the head nods at step frequency.
    """
    b, g = body, gait
    cycle = rng.uniform(*g.cycle_frames)
    cycle = max(cycle, length / g.max_strides)
    stride = rng.uniform(*g.stride)
    phase0 = rng.uniform(0.0, 1.0)
    arm = np.deg2rad(rng.uniform(*g.arm_swing_deg))
    elbow_range = np.deg2rad(rng.uniform(*g.elbow_range_deg))
    nod = np.deg2rad(rng.uniform(*g.nod_deg))
    nod_phase, drift_phase, lean_phase = rng.uniform(0.0, 2.0 * np.pi, 3)
    turn = np.deg2rad(b.turn_deg)
    leg = b.thigh + b.shin

    # rest pose: standing straight, limbs hanging, feet flat, near hip at x = 0
    hip_r = np.array([0.0, -(leg + b.ankle_height)])
    hip_l = hip_r + (b.hip_width * math.sin(turn), -b.far_rise)
    sh_r = hip_r + (-0.005, -b.hip_to_shoulder)
    sh_l = sh_r + (b.shoulder_width * math.sin(turn), -b.far_rise)
    neck = hip_r + (0.01, -(b.hip_to_shoulder + 0.025))

    def leg_rest(hip):
        knee = hip + (0.0, b.thigh)
        ankle = knee + (0.0, b.shin)
        return knee, ankle

    # side-on: belly, chest, shoulders, back, buttocks (chest depth ~0.14 of height)
    torso = hip_r + np.array([(-0.06, 0.035), (0.06, 0.035), (0.075, -0.05),
                              (0.065, -0.16), (0.08, -0.24), (0.065, -0.305),
                              (0.02, -0.34), (-0.04, -0.325), (-0.072, -0.27),
                              (-0.065, -0.13), (-0.082, -0.03)])
    hc = hip_r + (0.025, -(b.hip_to_shoulder + 0.105))     # head centre
    rx, ry = 0.062, 0.068                                    # head half-width, half-height
    # from the nose round the crown to the nape (angles on screen, y down), then chin and
    # neck: the neck stub reaches below the neck pivot so the pivot is inside the head
    arc = np.deg2rad([-25, -60, -100, -140, -180, -220, -260])
    head = [hc + (1.12 * rx, 0.0)]                           # the nose
    head += [hc + (rx * math.cos(a), ry * math.sin(a)) for a in arc]
    head += [hc + (-0.03, 0.06), neck + (-0.022, 0.022), neck + (0.028, 0.022),
             hc + (0.05, 0.045)]
    head = np.array(head)
    foot_pts = np.array([(-0.035, -0.025), (0.025, -0.022), (0.08, 0.008), (b.toe, 0.03),
                         (b.toe, b.ankle_height), (-b.heel, b.ankle_height),
                         (-b.heel - 0.014, 0.018)])
    parts = []
    joints = []
    hues = (rng.uniform() + np.arange(12) * 0.618034) % 1.0
    kinds = TEXTURE_KINDS
    # paint order back to front: far arm, far leg, torso, head, near leg, near arm
    layer = {"forearm_l": 0, "upper_arm_l": 1, "foot_l": 2, "shin_l": 3, "thigh_l": 4,
             "torso": 5, "head": 6, "foot_r": 7, "shin_r": 8, "thigh_r": 9,
             "upper_arm_r": 10, "forearm_r": 11}
    far_shade = 0.55

    def add(name, poly, kind_i):
        shade = far_shade if name.endswith("_l") else 1.0
        parts.append(PartDesign(name, poly, float(layer[name]), kinds[kind_i % len(kinds)],
                                float(hues[len(parts)]), shade))

    add("torso", torso, 1)
    add("head", head, 2)
    joints.append(("torso", "head", neck))
    for side, hip, sh in (("l", hip_l, sh_l), ("r", hip_r, sh_r)):
        knee, ankle = leg_rest(hip)
        elbow = sh + (0.0, b.upper_arm)
        add(f"upper_arm_{side}", _limb_polygon(sh, b.upper_arm, 0.062, 0.048, 0.04, 0.03), 0)
        add(f"forearm_{side}", _limb_polygon(elbow, b.forearm, 0.046, 0.034, 0.03, 0.035,
                                              hand=0.012), 3)
        add(f"thigh_{side}", _limb_polygon(hip, b.thigh, 0.095, 0.062, 0.05, 0.035), 4)
        add(f"shin_{side}", _limb_polygon(knee, b.shin, 0.06, 0.038, 0.035, 0.022), 0)
        add(f"foot_{side}", foot_pts + ankle, 3)
        joints += [("torso", f"upper_arm_{side}", sh), (f"upper_arm_{side}", f"forearm_{side}", elbow),
                   ("torso", f"thigh_{side}", hip), (f"thigh_{side}", f"shin_{side}", knee),
                   (f"shin_{side}", f"foot_{side}", ankle)]

    # -- motion, as functions of the near leg's stride phase P ------------------------
    def pose_at(P):
        P = np.asarray(P, dtype=np.float64)
        lean = np.deg2rad(g.lean_deg + g.lean_wobble_deg
                          * np.cos(4 * np.pi * (P - g.mid_stance) + lean_phase))
        bob = g.bob * np.cos(4 * np.pi * (P - g.mid_stance))
        hip_x = (P - g.mid_stance) * stride + b.heel      # near ankle under the hip at mid-stance
        R = _rot_many(lean)
        far_hip_off = np.einsum("fij,j->fi", R, hip_l - hip_r)
        feet = {"r": foot_motion(P, 0.0, stride, b, g),
                "l": foot_motion(P + 0.5, -0.5 * stride + (hip_l - hip_r)[0], stride, b, g)}
        return lean, bob, hip_x, R, far_hip_off, feet

    # the pelvis height: as high as both legs allow over a whole stride (knee_reach)
    Pd = np.linspace(0.0, 1.0, 721)[:-1]
    lean, bob, hip_x, R, far_off, feet = pose_at(Pd)
    reach = g.knee_reach * leg
    h0 = np.inf
    for side, off in (("r", np.zeros_like(far_off)), ("l", far_off)):
        ank = feet[side][0]
        dx = ank[:, 0] - (hip_x + off[:, 0])
        # hip y (up is -y) = -(h0 + bob) + off_y;  need |hip - ankle| <= reach
        h_allow = -ank[:, 1] + np.sqrt(reach ** 2 - dx ** 2) - bob + off[:, 1]
        h0 = min(h0, float(h_allow.min()))

    t = np.arange(length, dtype=np.float64)
    P = phase0 + t / cycle
    lean, bob, hip_x, R, far_off, feet = pose_at(P)
    hip_near = np.stack([hip_x, -(h0 + bob)], -1)
    hip_far = hip_near + far_off
    down = np.array([0.0, 1.0])
    absolute = {"torso": lean}
    for side, hip in (("r", hip_near), ("l", hip_far)):
        ankle, foot_rot = feet[side]
        knee = two_link_knee(hip, ankle, b.thigh, b.shin)
        absolute[f"thigh_{side}"] = _angle_between(down, knee - hip)
        absolute[f"shin_{side}"] = _angle_between(down, ankle - knee)
        absolute[f"foot_{side}"] = foot_rot
    for side, opp in (("r", 0.5), ("l", 0.0)):
        # the arm swings forward with the opposite leg; forward swing turns the hanging
        # arm anticlockwise on screen (negative angle)
        arm_phase = 2 * np.pi * (P + opp - g.arm_lag)
        swing = -np.deg2rad(g.arm_back_deg) + arm * np.cos(arm_phase)
        flex = np.deg2rad(g.elbow_deg) + elbow_range * (0.5 + 0.5 * np.cos(arm_phase - 0.3))
        absolute[f"upper_arm_{side}"] = lean - swing
        absolute[f"forearm_{side}"] = lean - swing - flex
    absolute["head"] = lean + nod * np.sin(4 * np.pi * P + nod_phase) \
        + np.deg2rad(g.head_drift_deg) * np.sin(2 * np.pi * P / 2.7 + drift_phase)

    parent = {c: p for p, c, _ in joints}
    rel = {c: absolute[c] - absolute[p] for c, p in parent.items()}
    design = SceneDesign("walker", parts, joints, "torso", np.zeros((length, 0)), "torso",
                         ground_y=0.0)
    skel = design_skeleton(design)
    c = reference_centroid(torso)
    # the torso turns by `lean` about the near hip, which moves to hip_near:
    # x -> R (x - hip_r) + hip_near  ==  R (x - c) + c + t  with  t = R (c - hip_r) + hip_near - c
    t_root = np.einsum("fij,j->fi", R, c - hip_r) + hip_near - c
    design.values = design_values(skel, lean, t_root, 1.0, rel)
    return design


# ---------------------------------------------------------------------------- random tree


@dataclass(frozen=True)
class RandomTreeShape:
    """Geometry of a random tree (design units; the root is about 0.6 across)."""

    root_radius: float = 0.3
    child_length: tuple[float, float] = (0.45, 0.8)
    child_width: tuple[float, float] = (0.12, 0.22)
    vertices: tuple[int, int] = (4, 12)       # inclusive
    max_children: int = 3
    pivot_depth: float = 0.7      # pivot sits this far from the parent's centre to its edge
    back: float = 0.15            # fraction of a child's length behind its pivot
    pivot_margin: float = 0.25    # pivot at least this fraction of the child's half-width inside both
    spread_deg: float = 55.0      # a child's direction: its parent's, give or take this


@dataclass(frozen=True)
class RandomTreeMotion:
    """Smooth random motion; every joint sweeps at least ``min_range_deg``."""

    joint_deg: tuple[float, float] = (30.0, 55.0)
    min_range_deg: float = 35.0
    cycles: tuple[float, float] = (0.5, 2.0)      # per 100 frames
    root_turn_deg: float = 20.0
    root_travel: float = 0.25
    root_scale: float = 0.08      # the root's LCAT scale wanders by this much (eq. 7.25's s)
    terms: int = 3


def _random_limb(rng, pivot, direction, shape: RandomTreeShape) -> np.ndarray:
    """A random star-shaped polygon elongated along ``direction`` from ``pivot``."""
    from shapely.geometry import Point, Polygon
    for _ in range(200):
        n = int(rng.integers(shape.vertices[0], shape.vertices[1] + 1))
        ln = rng.uniform(*shape.child_length)
        wd = rng.uniform(*shape.child_width)
        u = np.array([math.cos(direction), math.sin(direction)])
        v = np.array([-u[1], u[0]])
        centre = pivot + u * (ln / 2 - shape.back * ln)
        ang = (np.arange(n) + rng.uniform(-0.3, 0.3, n)) * 2 * np.pi / n + rng.uniform(0, 2 * np.pi)
        rad = rng.uniform(0.88, 1.0, n)
        pts = centre + (rad * np.cos(ang) * ln / 2)[:, None] * u + (rad * np.sin(ang) * wd / 2)[:, None] * v
        poly = Polygon(pts)
        if poly.is_valid and poly.contains(Point(pivot)) and \
                poly.exterior.distance(Point(pivot)) > shape.pivot_margin * wd / 2:
            return pts
    raise RuntimeError("random_tree: could not place a limb")  # pragma: no cover


def random_tree_design(length: int, rng: np.random.Generator, parts: int = 6,
                       shape: RandomTreeShape = RandomTreeShape(),
                       motion: RandomTreeMotion = RandomTreeMotion()) -> SceneDesign:
    """A random planar articulated tree of ``parts`` features ``part00`` (root) ...

    Each child hangs from a pivot inside its parent (``pivot_depth`` of the way to the
    parent's edge) and its polygon contains the pivot with a margin, so every pivot lies
    in both polygons (the thesis's quality term Phi, eq. 7.24, assumes so).
    """
    from shapely.geometry import LineString, Point, Polygon
    n = int(parts)
    k = int(rng.integers(6, 11))
    ang = np.sort(rng.uniform(0, 2 * np.pi, k))
    rad = shape.root_radius * rng.uniform(0.75, 1.0, k)
    aspect = rng.uniform(0.6, 1.0)
    root = np.stack([rad * np.cos(ang), aspect * rad * np.sin(ang)], -1)
    polys = [root]
    heading = [0.0]
    depth = [0]
    children = [0]
    joints = []
    for i in range(1, n):
        for _ in range(200):
            ok = [j for j in range(i) if children[j] < shape.max_children]
            w = np.array([1.0 / (1 + depth[j]) ** 2 for j in ok])
            par = int(rng.choice(ok, p=w / w.sum()))
            ppoly = Polygon(polys[par])
            c = np.asarray(ppoly.centroid.coords[0])
            if par == 0:
                d = rng.uniform(0, 2 * np.pi)
            else:
                d = heading[par] + np.deg2rad(rng.uniform(-shape.spread_deg, shape.spread_deg))
            ray = LineString([c, c + 10.0 * np.array([math.cos(d), math.sin(d)])])
            hit = ray.intersection(ppoly.exterior)
            if hit.is_empty:
                continue
            dist = min(Point(c).distance(g) for g in getattr(hit, "geoms", [hit]))
            pivot = c + shape.pivot_depth * dist * np.array([math.cos(d), math.sin(d)])
            if ppoly.exterior.distance(Point(pivot)) < 0.02:
                continue
            break
        polys.append(_random_limb(rng, pivot, d, shape))
        heading.append(d)
        depth.append(depth[par] + 1)
        children[par] += 1
        children.append(0)
        joints.append((f"part{par:02d}", f"part{i:02d}", pivot))
    names = [f"part{i:02d}" for i in range(n)]
    layers = rng.permutation(n).astype(float)
    hues = (rng.uniform() + np.arange(n) * 0.618034) % 1.0
    pd = [PartDesign(nm, p, layers[i], TEXTURE_KINDS[i % len(TEXTURE_KINDS)], hues[i])
          for i, (nm, p) in enumerate(zip(names, polys))]
    t = np.arange(length, dtype=np.float64)
    rel = {}
    min_range = np.deg2rad(motion.min_range_deg)
    for _, child, _ in joints:
        sig = SmoothSignal.random(rng, motion.terms, motion.cycles,
                                  np.deg2rad(rng.uniform(*motion.joint_deg)))(t)
        rel[child] = ensure_range(sig, min_range)
    tx = SmoothSignal.random(rng, motion.terms, motion.cycles, motion.root_travel)(t)
    ty = SmoothSignal.random(rng, motion.terms, motion.cycles, motion.root_travel)(t)
    turn = SmoothSignal.random(rng, motion.terms, motion.cycles,
                               np.deg2rad(motion.root_turn_deg))(t)
    scale = 1.0 + SmoothSignal.random(rng, motion.terms, motion.cycles, motion.root_scale)(t)
    design = SceneDesign("random_tree", pd, joints, "part00", np.zeros((length, 0)), CENTRE_ROOT)
    design.values = design_values(design_skeleton(design), turn, np.stack([tx, ty], -1),
                                  scale, rel)
    return design


# ============================================================================ scenes


def build_scene(scene: str = "metronome", length: int = 100, first_frame: int = 1001,
                width: int = 960, height: int = 540, seed: int = 0,
                parts: int = 6) -> SceneModel:
    """Design, place and texture a scene: everything but the pixels (cheap).

    Deterministic from ``seed``: one generator per (seed, scene) drives the motion, the
    shapes, the colours and the background.  ``parts`` is used by ``random_tree`` only.
    """
    if scene not in SCENES:
        raise ValueError(f"unknown scene {scene!r}; one of {', '.join(SCENES)}")
    if length < 2:
        raise ValueError("a scene needs at least 2 frames")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), SCENES.index(scene)]))
    if scene == "metronome":
        design = metronome_design(length, rng)
    elif scene == "contraption":
        design = contraption_design(length, rng)
    elif scene == "walker":
        design = walker_design(length, rng)
    else:
        design = random_tree_design(length, rng, parts)
    model = place_design(design, int(width), int(height), int(first_frame), rng)
    model.identity = hash_values("SceneModel", scene, length, first_frame, width, height,
                                 seed, parts if scene == "random_tree" else 0)
    return model


def scene_poses(model: SceneModel) -> Poses:
    """The truth poses of a scene (eq. 7.25, pose.py conventions), with layers."""
    return Poses(model.values, model.labels, model.skeleton, model.frames,
                 layers=model.constant_layers(len(model.frames)))


def scene_tracks(model: SceneModel, values: np.ndarray | None = None, frames=None,
                 noise: float = 0.0, seed: int = 0, layers=None,
                 roto_error: float = 0.0, plate_to_ref: np.ndarray | None = None) -> Tracks:
    """Tracks of the scene at pose ``values`` (default: its truth), plus vertex noise.

    Polygons are ``forward_kinematics(model.skeleton, values, labels)`` exactly, in
    plate coordinates if ``plate_to_ref`` ``(frames, 3, 3)`` (a moving camera; the
    polygons are mapped by its inverses) is given, offset by ``roto_error`` pixels if
    it is not 0 (:func:`offset_polygons`; negative = inside the part), then Gaussian noise of std ``noise`` pixels is added to every
    vertex coordinate (the thesis's G(0, sigma), 7.2.5); the truth stays exact.  The
    noise has its own seeded stream, so changing ``noise`` does not change the motion.
    """
    values = model.values if values is None else np.asarray(values, dtype=np.float64)
    polys = add_vertex_noise(scene_polygons(model, values, roto_error, plate_to_ref),
                             noise, seed)
    return _scene_tracks_of(model, polys, frames, layers)


def scene_polygons(model: SceneModel, values: np.ndarray, roto_error: float = 0.0,
                   plate_to_ref: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The noise-free polygons of :func:`scene_tracks` (forward kinematics, into the
    plate, offset by ``roto_error``), in forward-kinematics order."""
    polys = forward_kinematics(model.skeleton, values, model.labels)
    if plate_to_ref is not None:
        to_plate = np.linalg.inv(np.asarray(plate_to_ref, dtype=np.float64))
        polys = {f: np.stack([apply_homography(G, q) for G, q in zip(to_plate, p)])
                 for f, p in polys.items()}
    if roto_error != 0.0:
        polys = {f: offset_polygons(p, roto_error) for f, p in polys.items()}
    return polys


def add_vertex_noise(polys: dict[str, np.ndarray], noise: float,
                     seed: int) -> dict[str, np.ndarray]:
    """``polys`` plus Gaussian noise of std ``noise`` px on every vertex coordinate,
    drawn from the seeded vertex-noise stream in ``polys``' order (unchanged if
    ``noise`` is 0)."""
    if noise > 0:
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), NOISE_STREAM]))
        polys = {f: p + rng.normal(0.0, float(noise), p.shape) for f, p in polys.items()}
    return polys


def _scene_tracks_of(model: SceneModel, polys: dict[str, np.ndarray], frames=None,
                     layers=None) -> Tracks:
    frames = model.frames if frames is None else np.asarray(frames)
    if layers is None:
        layers = model.constant_layers(len(frames))
    return Tracks(frames, model.image_size, {f: polys[f] for f in model.features}, layers)


#: SeedSequence key of the vertex-noise stream (apart from the scene's own stream)
NOISE_STREAM = 1000


def render_frame(model: SceneModel, transforms: Mapping[str, tuple[np.ndarray, np.ndarray]],
                 layers: Mapping[str, float] | None = None, exact: bool = False,
                 background: np.ndarray | None = None) -> np.ndarray:
    """Render one frame: float32 ``(h, w, 4)`` RGBA, alpha 1 everywhere.

    ``transforms[f] = (A (2, 2), b (2,))`` maps part ``f``'s frame-1 reference
    coordinates to the frame.  Parts are painted back to front by ``layers`` (default
    the scene's), each its texture tile warped by the part's transform (cv2.warpAffine,
    bilinear) inside its bounding box, masked by the polygon's exact coverage.

    ``exact`` instead maps every pixel centre of the box back through the inverse
    transform and evaluates the procedural texture there (vectorised numpy): the
    reference the tile warp is measured against (within ~1%), several times slower.
    ``background`` (``(h, w, 4)``) replaces the scene's static background (the set as
    a moving camera sees it).
    """
    w, h = model.image_size
    out = (model.background_image() if background is None else background).copy()
    layers = model.layers if layers is None else layers
    names = model.features
    for f in sorted(names, key=lambda f: (layers[f], names.index(f))):
        A, b = (np.asarray(v, dtype=np.float64) for v in transforms[f])
        if not (np.isfinite(A).all() and np.isfinite(b).all()):
            continue
        poly = model.skeleton.features[f].reference @ A.T + b
        box = polygon_bbox(poly, (h, w), pad=1)
        if box is None:
            continue
        cov = coverage_in_box(poly, box)
        bh, bw = box.shape
        if exact:
            xs = box.x0 + 0.5 + np.arange(bw)
            ys = box.y0 + 0.5 + np.arange(bh)
            pix = np.stack(np.meshgrid(xs, ys), -1)
            ref = (pix - b) @ np.linalg.inv(A).T
            tex = np.ones((bh, bw, 4), np.float32)
            tex[..., :3] = texture_rgb(model.textures[f], ref)
        else:
            tile, lo = model.texture_tile(f)
            # output pixel (u, v) of the box is the point box0 + (u, v) + 0.5 = A X + b,
            # tile pixel (c, r) the reference point X = lo + (c, r) + 0.5: an affine map
            # tile -> box
            shift = A @ (lo + 0.5) + b - (np.array([box.x0, box.y0]) + 0.5)
            M = np.hstack([A, shift[:, None]])
            tex = cv2.warpAffine(tile, M, (bw, bh), flags=cv2.INTER_LINEAR,
                                 borderMode=cv2.BORDER_REPLICATE)
        # all four channels: alpha stays 1 (1 + a (1 - 1)) and the view is contiguous
        view = out[box.slices]
        over(view, tex, cov, out=view)
    return out


def frame_transforms(model: SceneModel, values_row: np.ndarray) -> dict:
    """Each part's transform ``(A (2, 2), b (2,))`` from frame 1 at one pose row."""
    out = {}
    for tree in model.skeleton.trees:
        tf = tree_transforms(model.skeleton, tree, np.atleast_2d(values_row), model.labels)
        out.update({f: (A[0], b[0]) for f, (A, b) in tf.items()})
    return out


# ============================================================================ realism


#: SeedSequence key of the camera-shake stream
SHAKE_STREAM = 1002

#: keys of the camera_shake param and their defaults (amplitude px, roll degrees,
#: zoom percent, seed); a key left out is 0 (seed: the scene's seed)
SHAKE_KEYS = ("amplitude", "roll", "zoom", "seed")

#: the shake's frequencies: cycles per 100 frames (at 25 fps, 0.25-1.5 Hz: a hand-held
#: camera's sway, not its tremor)
SHAKE_CYCLES = (1.0, 6.0)
SHAKE_TERMS = 4


def check_camera_shake(value) -> None:
    """Validation of the camera_shake param: a JSON object of :data:`SHAKE_KEYS`,
    amounts >= 0, seed a non-negative integer (ValueError naming what is wrong)."""
    if not isinstance(value, dict):
        raise ValueError(f"must be an object like {{\"amplitude\": 20, \"roll\": 2, "
                         f"\"zoom\": 3, \"seed\": 0}} or null, got {value!r}")
    unknown = sorted(set(value) - set(SHAKE_KEYS))
    if unknown:
        raise ValueError(f"unknown key(s) {unknown}; the keys are {list(SHAKE_KEYS)}")
    for k, v in value.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                or v < 0:
            raise ValueError(f"{k!r} must be a number >= 0, got {v!r}")
        if k == "seed" and float(v) != int(v):
            raise ValueError(f"'seed' must be an integer, got {v!r}")


@dataclass(frozen=True)
class CameraShake:
    """A hand-held camera's image motion: smooth random translation, roll and zoom.

    Each of x, y (pixels), roll (radians) and zoom (fraction) is a sum of
    :data:`SHAKE_TERMS` sinusoids (:class:`SmoothSignal`, 1/f amplitudes,
    :data:`SHAKE_CYCLES` per 100 frames) whose amplitudes sum to ``amplitude``, ``roll``,
    ``zoom`` (its peak about its mean), minus its value at the scene's first frame, so
    the first frame is the reference (identity); measured from it a component can reach
    twice its amplitude, and over 100 frames typically reaches about its amplitude.  The plate at time t sees the set (reference space)
    through the similarity ``x_ref = c + (1 + zoom) R(roll) (x - c) + (tx, ty)`` about
    the image centre ``c``: :meth:`homographies` gives that plate -> reference map,
    analytic, so it can be sampled inside a frame for motion blur.
    """

    amplitude: float
    roll_deg: float
    zoom_percent: float
    seed: int
    first_frame: int
    image_size: tuple[int, int]

    @staticmethod
    def from_param(value, seed: int, first_frame: int, image_size) -> "CameraShake | None":
        if value is None:
            return None
        check_camera_shake(value)
        return CameraShake(float(value.get("amplitude", 0.0)), float(value.get("roll", 0.0)),
                           float(value.get("zoom", 0.0)), int(value.get("seed", seed)),
                           int(first_frame), (int(image_size[0]), int(image_size[1])))

    def _signals(self):
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, SHAKE_STREAM]))
        amp = (self.amplitude, self.amplitude, np.deg2rad(self.roll_deg),
               self.zoom_percent / 100.0)
        return [SmoothSignal.random(rng, SHAKE_TERMS, SHAKE_CYCLES, a) for a in amp]

    def homographies(self, times) -> np.ndarray:
        """``(n, 3, 3)`` plate -> reference maps at (fractional) frame ``times``."""
        t = np.atleast_1d(np.asarray(times, dtype=np.float64)) - self.first_frame
        tx, ty, roll, zoom = (sig(t) - sig(0.0) for sig in self._signals())
        k = 1.0 + zoom
        c, s_ = k * np.cos(roll), k * np.sin(roll)
        centre = np.array(self.image_size, dtype=np.float64) / 2.0
        H = np.zeros((len(t), 3, 3))
        H[:, 0, 0], H[:, 0, 1], H[:, 1, 0], H[:, 1, 1] = c, -s_, s_, c
        H[:, 0, 2] = centre[0] - (c * centre[0] - s_ * centre[1]) + tx
        H[:, 1, 2] = centre[1] - (s_ * centre[0] + c * centre[1]) + ty
        H[:, 2, 2] = 1.0
        return H

    def margin(self) -> int:
        """Pixels of set beyond the image the camera can see: a bound on how far a
        plate pixel maps from itself (twice the translation + (zoom + roll) x the
        half-diagonal, 1.07 for the zoom's own growth),
        rounded up to a multiple of 4 (the background noise's coarse grid) plus 4."""
        w, h = self.image_size
        reach = 2.0 * (math.sqrt(2.0) * self.amplitude
                       + (self.zoom_percent / 100.0 + np.deg2rad(self.roll_deg)) * 1.07
                       * 0.5 * math.hypot(w, h))
        return int(4 * math.ceil(reach / 4.0) + 4)


def apply_homography(H: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``points`` ``(..., 2)`` mapped by the 3x3 ``H`` (column vectors, divided by w)."""
    p = np.asarray(points, dtype=np.float64)
    q = p @ H[:2, :2].T + H[:2, 2]
    w = p @ H[2, :2] + H[2, 2]
    return q / w[..., None]


def camera_view(model: SceneModel, transforms, plate_to_ref: np.ndarray, margin: int):
    """What the moving camera sees: the part transforms composed with the reference ->
    plate similarity (still affine, so the parts are rendered exactly through it) and
    the overscan background canvas warped into the plate (bicubic: the set is smooth)."""
    G = np.linalg.inv(plate_to_ref)
    GA, Gb = G[:2, :2], G[:2, 2]
    moved = {f: (GA @ A, GA @ b + Gb) for f, (A, b) in transforms.items()}
    w, h = model.image_size
    canvas = model.background_canvas(margin)
    # plate pixel (u, v) has centre (u, v) + 0.5 -> reference H (.) -> canvas index
    # reference + margin - 0.5
    H = plate_to_ref
    M = np.hstack([H[:2, :2], (H[:2, :2] @ [0.5, 0.5] + H[:2, 2] + margin - 0.5)[:, None]])
    bg = cv2.warpAffine(canvas, M, (w, h), flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP,
                        borderMode=cv2.BORDER_REFLECT)
    bg[..., 3] = 1.0
    return moved, bg


@dataclass(frozen=True)
class Realism:
    """How the camera degrades the ideal render (issue 19): all off by default.

    ``motion_blur`` is the shutter as a fraction of the frame interval, centred on the
    frame time; ``grain`` the std of Gaussian sensor noise added to the display-referred
    (sRGB-encoded) image; ``quantise`` rounds the display-referred image to 8 bits.
    The frames stay scene-linear float: encode, degrade, decode.  ``seed`` seeds the
    grain (its own stream per frame, so frame n's grain does not depend on which frames
    were rendered before it).
    """

    motion_blur: float = 0.0
    grain: float = 0.0
    quantise: bool = False
    seed: int = 0
    camera: CameraShake | None = None

    @property
    def is_ideal(self) -> bool:
        return (self.motion_blur == 0.0 and self.grain == 0.0 and not self.quantise
                and self.camera is None)


#: SeedSequence key of the grain stream (apart from the scene's and the vertex noise's)
GRAIN_STREAM = 1001

#: the largest image-space step, pixels, between two sub-frame samples of the shutter:
#: a moving edge then averages over samples closer than half a pixel, a ramp without
#: visible steps
BLUR_SAMPLE_STEP = 0.25

#: sub-frame samples per frame are bounded (the cost is one render each)
BLUR_SAMPLES_MAX = 96


def shutter_times(frame: float, shutter: float, samples: int) -> np.ndarray:
    """Sample times of a shutter open over ``shutter`` of a frame interval centred on
    ``frame``: the midpoints of ``samples`` equal sub-intervals (midpoint rule for the
    time integral the sensor performs)."""
    k = (np.arange(samples) + 0.5) / samples - 0.5
    return float(frame) + float(shutter) * k


class PoseCurve:
    """Pose values between frames: a cubic spline through the frames' poses.

    The root's ``(phi, r)`` are splined as the Cartesian translation ``r (cos phi,
    sin phi)`` (phi jumps where r passes near 0; the translation does not), every other
    component (angles already unwrapped, scale) as it is.  A time whose nearest frame
    has no pose (NaN) gets none.
    """

    def __init__(self, frames, values, labels, roots):
        from scipy.interpolate import CubicSpline
        self.frames = np.asarray(frames, dtype=np.float64)
        v = np.array(values, dtype=np.float64)
        self.labels = tuple(labels)
        col = {lab: i for i, lab in enumerate(self.labels)}
        self.polar = [(col[f"{r}.phi"], col[f"{r}.r"]) for r in roots]
        for ip, ir in self.polar:
            v[:, ip], v[:, ir] = v[:, ir] * np.cos(v[:, ip]), v[:, ir] * np.sin(v[:, ip])
        self.valid = np.isfinite(v).all(1)
        self.t, self.v = self.frames[self.valid], v[self.valid]
        self.spline = CubicSpline(self.t, self.v, axis=0) if len(self.t) >= 4 else None

    def _values(self, times: np.ndarray) -> np.ndarray:
        if self.spline is not None:
            return np.asarray(self.spline(times), dtype=np.float64)
        if len(self.t) >= 2:
            return np.stack([np.interp(times, self.t, self.v[:, j])
                             for j in range(self.v.shape[1])], -1)
        if len(self.t) == 1:
            return np.repeat(self.v, len(times), 0)
        return np.full((len(times), len(self.labels)), np.nan)

    def __call__(self, times) -> np.ndarray:
        times = np.atleast_1d(np.asarray(times, dtype=np.float64))
        out = self._values(times).reshape(len(times), -1).copy()
        nearest = np.clip(np.searchsorted(self.frames, times - 0.5), 0, len(self.frames) - 1)
        out[~self.valid[nearest]] = np.nan
        for ip, ir in self.polar:
            x, y = out[:, ip].copy(), out[:, ir].copy()
            out[:, ip], out[:, ir] = np.arctan2(y, x), np.hypot(x, y)
        return out


def blur_samples(model: SceneModel, values_around: np.ndarray, shutter: float,
                 camera: "CameraShake | None" = None, times=None) -> int:
    """Sub-frame samples for one frame: enough that no vertex of any part, and no
    corner of the image under a moving ``camera``, moves more than
    :data:`BLUR_SAMPLE_STEP` pixels between two samples, given the poses at a few
    evenly spaced times across the shutter (``values_around`` ``(k, dims)``)."""
    if shutter <= 0.0:
        return 1
    path = 0.0
    ok = np.isfinite(values_around).all(1)
    if ok.sum() >= 2:
        polys = forward_kinematics(model.skeleton, values_around[ok], model.labels)
        for p in polys.values():
            step = np.linalg.norm(np.diff(p, axis=0), axis=-1)     # (k-1, V)
            path = max(path, float(np.nan_to_num(step).sum(0).max()))
    if camera is not None and times is not None:
        w, h = model.image_size
        corners = np.array([[0, 0], [w, 0], [w, h], [0, h]], dtype=np.float64)
        seen = np.stack([apply_homography(np.linalg.inv(H), corners)
                         for H in camera.homographies(times)])
        cam = float(np.linalg.norm(np.diff(seen, axis=0), axis=-1).sum(0).max())
        # the parts' plate motion is at most their own plus the camera's
        path += cam
    # the probes are midpoints: they span (k - 1) / k of the open shutter
    k = len(values_around)
    path *= k / max(k - 1, 1)
    return int(np.clip(math.ceil(path / BLUR_SAMPLE_STEP), 2, BLUR_SAMPLES_MAX))


def encode_srgb(linear) -> np.ndarray:
    """Scene-linear to sRGB display values, not clipped (the exact inverse of
    :func:`srgb_to_linear` on [0, 1], extended as odd-symmetric beyond)."""
    x = np.asarray(linear, dtype=np.float64)
    a = np.abs(x)
    enc = np.where(a <= 0.0031308, 12.92 * a, 1.055 * np.power(a, 1 / 2.4) - 0.055)
    return np.sign(x) * enc


def decode_srgb(display) -> np.ndarray:
    """sRGB display values to scene-linear, odd-symmetric beyond [0, 1] (grain can push
    a value just past either end when it is not quantised)."""
    c = np.asarray(display, dtype=np.float64)
    return np.sign(c) * srgb_to_linear(np.abs(c))


def degrade_display(rgb: np.ndarray, grain: float, quantise: bool,
                    rng: np.random.Generator | None) -> np.ndarray:
    """Sensor grain and 8-bit rounding applied where a camera applies them: to the
    display-referred image.  ``rgb`` is scene-linear ``(h, w, 3)``; the result is
    scene-linear float32 again (encode, add N(0, grain), round to /255, decode)."""
    d = encode_srgb(rgb)
    if grain > 0.0:
        d = d + rng.normal(0.0, float(grain), d.shape)
    if quantise:
        d = np.round(np.clip(d, 0.0, 1.0) * 255.0) / 255.0
    return decode_srgb(d).astype(np.float32)


class _RenderAtPoses:
    """The per-frame function of a scene's lazy Frames (picklable, for frame tasks)."""

    def __init__(self, model: SceneModel, frames, values, layers,
                 realism: Realism | None = None):
        self.model = model
        self.frames = np.asarray(frames, dtype=np.int64)
        self.index = {int(n): i for i, n in enumerate(frames)}
        self.values = np.asarray(values, dtype=np.float64)
        self.layers = layers
        self.realism = realism if realism is not None and not realism.is_ideal else None
        self._curve = None

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_curve"] = None          # rebuilt on first use
        return state

    def curve(self) -> PoseCurve:
        if self._curve is None:
            self._curve = PoseCurve(self.frames, self.values, self.model.labels,
                                    [t.root for t in self.model.skeleton.trees])
        return self._curve

    def render(self, n: int) -> np.ndarray:
        """Frame ``n`` as RGBA float32, through the shutter and the sensor."""
        i = self.index[int(n)]          # Frames.frame refuses a frame it does not hold
        lay = None if self.layers is None else {f: float(v[i]) for f, v in self.layers.items()}
        real = self.realism
        if real is None:
            return render_frame(self.model, frame_transforms(self.model, self.values[i]), lay)
        if real.motion_blur > 0.0 and len(self.frames) > 1:
            curve = self.curve()
            probe_times = shutter_times(n, real.motion_blur, 9)
            m = blur_samples(self.model, curve(probe_times), real.motion_blur, real.camera,
                             probe_times)
            times = shutter_times(n, real.motion_blur, m)
            rows = curve(times)
        else:
            times, rows = np.array([float(n)]), self.values[i][None]
        cams = None if real.camera is None else real.camera.homographies(times)
        rgba = None
        for k, row in enumerate(rows):
            tf = frame_transforms(self.model, row)
            if cams is None:
                one = render_frame(self.model, tf, lay)
            else:
                tf, bg = camera_view(self.model, tf, cams[k], real.camera.margin())
                one = render_frame(self.model, tf, lay, background=bg)
            rgba = one if len(rows) == 1 else (
                one.astype(np.float64) if rgba is None else rgba + one)
        if len(rows) > 1:
            rgba = (rgba / len(rows)).astype(np.float32)
        if real.grain > 0.0 or real.quantise:
            rng = np.random.default_rng(np.random.SeedSequence(
                [int(real.seed), GRAIN_STREAM, int(n) - int(self.frames[0])]))
            rgba[..., :3] = degrade_display(rgba[..., :3], real.grain, real.quantise, rng)
        return rgba

    def __call__(self, n: int) -> Image:
        rgba = self.render(n)
        return Image({c: rgba[..., k] for k, c in enumerate("RGBA")},
                     {"nodegraph:scene": self.model.name, "nodegraph:frame": int(n)})


def scene_frames(model: SceneModel, values: np.ndarray | None = None, frames=None,
                 layers: Mapping[str, np.ndarray] | None = None,
                 realism: Realism | None = None) -> Frames:
    """The scene's plate as lazy ``Frames``: frame ``n`` is rendered when asked for,
    alone (RGBA float32, 25 fps), through ``realism`` (motion blur, grain, 8 bits)."""
    values = model.values if values is None else values
    frames = model.frames if frames is None else frames
    w, h = model.image_size
    identity = hash_values(model.identity, values, frames)
    if realism is not None and not realism.is_ideal:
        cam = realism.camera
        identity = hash_values(identity, realism.motion_blur, realism.grain,
                               realism.quantise, realism.seed,
                               None if cam is None else [cam.amplitude, cam.roll_deg,
                                                         cam.zoom_percent, cam.seed,
                                                         cam.first_frame])
    return Frames(frames, [(c, "float") for c in "RGBA"], (0, 0, w, h),
                  _RenderAtPoses(model, frames, values, layers, realism),
                  metadata={"framesPerSecond": [int(FPS), 1], "PixelAspectRatio": 1.0},
                  identity=identity)


def _similarity_to(src: np.ndarray, dst: np.ndarray):
    """Least-squares similarity ``(A (F, 2, 2), b (F, 2))`` taking ``src`` (V, 2) onto
    each of ``dst`` (F, V, 2) (complex-number Procrustes; NaN vertices ignored)."""
    zs = src[:, 0] + 1j * src[:, 1]
    A = np.full((len(dst), 2, 2), np.nan)
    b = np.full((len(dst), 2), np.nan)
    for i, d in enumerate(dst):
        ok = np.isfinite(d).all(-1)
        if ok.sum() < 2:
            continue
        zd = d[ok, 0] + 1j * d[ok, 1]
        s0 = zs[ok] - zs[ok].mean()
        a = np.vdot(s0, zd - zd.mean()) / np.vdot(s0, s0).real
        off = zd.mean() - a * zs[ok].mean()
        A[i] = [[a.real, -a.imag], [a.imag, a.real]]
        b[i] = [off.real, off.imag]
    return A, b


def poses_on_scene(model: SceneModel, poses: Poses) -> np.ndarray:
    """Pose values in the scene's own labels for given ``poses`` (edited or not).

    With the scene's labels the values are taken as they are (exact).  Otherwise (a
    skeleton recovered by the analysis, another root or order) each part's polygon is
    posed with the given skeleton and a similarity fitted from the scene's reference
    to it, and the truth values read off those transforms.
    """
    if tuple(poses.labels) == tuple(model.labels):
        return np.asarray(poses.values, dtype=np.float64)
    missing = [f for f in model.features if f not in poses.skeleton.features]
    if missing:
        raise ValueError(f"the poses do not describe the scene's parts {missing}")
    polys = forward_kinematics(poses.skeleton, poses.values, poses.labels)
    tf = {f: _similarity_to(model.skeleton.features[f].reference, polys[f])
          for f in model.features}
    return transforms_to_values(model.skeleton, tf, model.labels)


def offset_polygons(polygons: np.ndarray, distance: float) -> np.ndarray:
    """Every polygon offset outwards by ``distance`` pixels (inwards if negative), with
    mitre joins, keeping its vertices and their correspondence.

    Each edge's line moves ``distance`` along its outward normal and each vertex goes to
    where its two edges' moved lines meet: along the angle bisector by
    ``distance / cos(a / 2)`` (``a`` the turn between the edges' normals), which is
    shapely's ``buffer(distance, join_style="mitre")`` of the polygon for a simple
    polygon whose edges are all longer than the offset.  Mitres are limited to 5 times
    ``distance`` (shapely's default limit) at very sharp corners.  ``polygons`` is
    ``(..., V, 2)``; orientation (clockwise or not) is read per polygon; NaN stays NaN.
    """
    P = np.asarray(polygons, dtype=np.float64)
    if distance == 0.0:
        return P.copy()
    nxt = np.roll(P, -1, axis=-2)
    edge = nxt - P                                               # edge i: v_i -> v_i+1
    x, y = P[..., 0], P[..., 1]
    area2 = (x * nxt[..., 1] - nxt[..., 0] * y).sum(-1)          # twice the signed area
    orient = np.where(area2 >= 0.0, 1.0, -1.0)[..., None, None]
    length = np.linalg.norm(edge, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        normal = orient * np.stack([edge[..., 1], -edge[..., 0]], -1) / length
    # a zero-length edge borrows its neighbour's normal
    normal = np.where(length > 1e-12, normal, np.roll(normal, 1, axis=-2))
    n_in, n_out = np.roll(normal, 1, axis=-2), normal            # edges ending/starting at v_i
    bisector = n_in + n_out
    half_cos = 0.5 * np.linalg.norm(bisector, axis=-1, keepdims=True)   # cos(a / 2)
    # a spike folding straight back has no bisector of normals: it points along the edge
    along = np.roll(edge / np.where(length > 1e-12, length, 1.0), 1, axis=-2)
    with np.errstate(invalid="ignore", divide="ignore"):
        direction = np.where(half_cos > 1e-9, bisector / (2.0 * half_cos), along)
    reach = 1.0 / np.maximum(half_cos, 1.0 / MITRE_LIMIT)
    out = P + float(distance) * reach * direction
    flat_p, flat_o = P.reshape(-1, *P.shape[-2:]), out.reshape(-1, *P.shape[-2:])
    flat_n = (normal * float(distance)).reshape(flat_o.shape)
    return np.stack([_onto_buffer(a, _collapse_reversed_edges(a, b, n), distance)
                     for a, b, n in zip(flat_p, flat_o, flat_n)]).reshape(P.shape)


def _onto_buffer(polygon: np.ndarray, moved: np.ndarray, distance: float) -> np.ndarray:
    """Each mitred vertex put on the outline of shapely's mitred buffer of the polygon
    (the nearest point of it).  Where the polygon is an ordinary one the mitre points
    are on that outline already and nothing moves; at a spike sharper than the mitre
    limit, or one an inward offset eats away, the buffer is the true offset shape and
    the vertex goes to it instead of looping through the part."""
    import shapely
    if not np.isfinite(moved).all():
        return moved
    poly = shapely.make_valid(shapely.Polygon(polygon))
    grown = shapely.buffer(poly, float(distance), join_style="mitre",
                           mitre_limit=MITRE_LIMIT)
    if grown.is_empty:
        return moved
    if grown.geom_type != "Polygon":
        grown = max(getattr(grown, "geoms", [grown]), key=lambda g: g.area)
        if grown.geom_type != "Polygon":
            return moved
    coords = shapely.get_coordinates(grown.exterior)
    if (_signed_area(coords) >= 0.0) != (_signed_area(polygon) >= 0.0):
        coords = coords[::-1]                    # walk the outline the polygon's way
    ring = shapely.LineString(coords)
    at = shapely.line_locate_point(ring, shapely.points(moved))
    # keep the vertices in the outline's order (a vertex that would step back, as at
    # an eaten spike, waits where its predecessor is), so the polygon does not fold
    length = ring.length
    ahead = np.maximum.accumulate(np.mod(at - at[0], length))
    on = shapely.line_interpolate_point(ring, np.mod(at[0] + ahead, length))
    return shapely.get_coordinates(on)


def _signed_area(polygon: np.ndarray) -> float:
    x, y = polygon[:, 0], polygon[:, 1]
    return 0.5 * float((x * np.roll(y, -1) - np.roll(x, -1) * y).sum())


def _collapse_reversed_edges(before: np.ndarray, after: np.ndarray,
                             shift: np.ndarray) -> np.ndarray:
    """An edge shorter than the offset turns back on itself (an inward offset past a
    short toe, an outward one past a spike): it vanishes, as in the straight skeleton,
    both its vertices going to where the neighbouring edges' offset lines meet, so the
    vertex count stays and the polygon does not loop.  ``shift`` (V, 2) is each edge's
    offset vector (``distance`` times its outward normal)."""
    out = after.copy()
    if not np.isfinite(out).all():
        return out
    v = len(out)
    for _ in range(v):
        old_edge = np.roll(before, -1, 0) - before
        new_edge = np.roll(out, -1, 0) - out
        flipped = np.nonzero((old_edge * new_edge).sum(-1) < 0.0)[0]
        if not len(flipped):
            break
        k = int(flipped[0])
        a, b = (k - 1) % v, (k + 1) % v
        # line of edge i after the offset: through before[i] + shift[i], along old_edge[i]
        pa, da = before[a] + shift[a], old_edge[a]
        pb, db = before[b] + shift[b], old_edge[b]
        m = np.array([da, -db]).T
        if abs(np.linalg.det(m)) > 1e-12:
            t = np.linalg.solve(m, pb - pa)[0]
            meet = pa + t * da
        else:
            meet = 0.5 * (out[k] + out[(k + 1) % v])
        out[k] = out[(k + 1) % v] = meet
        before = before.copy()
        before[k] = before[(k + 1) % v] = 0.5 * (before[k] + before[(k + 1) % v])
    return out


#: the longest mitre, in multiples of the offset distance (shapely's default)
MITRE_LIMIT = 5.0


def key_tracks(tracks: Tracks, key_frames) -> Tracks:
    """``tracks`` kept at ``key_frames`` only, NaN elsewhere (a roto artist's key
    shapes: sparse Tracks, layers and confidence kept)."""
    keep = np.isin(tracks.frames, np.asarray(list(key_frames), dtype=np.int64))
    polys = {f: np.where(keep[:, None, None], p, np.nan) for f, p in tracks.polygons.items()}
    return Tracks(tracks.frames, tracks.image_size, polys, tracks.layers,
                  dict(tracks.confidence))


def resolve_key_frames(key_frames, frames) -> list[int]:
    """The key frames asked for (a frame-list string, a list, or None for the first
    frame), checked against the scene's ``frames``; ValueError naming any outside."""
    from ..graph.framelist import parse_frame_list
    frames = [int(n) for n in frames]
    if key_frames is None:
        return frames[:1]
    keys = parse_frame_list(key_frames) if isinstance(key_frames, str) else \
        [int(k) for k in key_frames]
    have = set(frames)
    outside = [k for k in keys if k not in have]
    if outside:
        raise ValueError(f"key_frames {outside} are outside the scene's frames "
                         f"{frames[0]}-{frames[-1]}")
    return keys


def synthetic_scene(scene: str = "metronome", length: int = 100, first_frame: int = 1001,
                    width: int = 960, height: int = 540, noise: float = 0.0, seed: int = 0,
                    parts: int = 6, poses: Poses | None = None, motion_blur: float = 0.0,
                    grain: float = 0.0, quantise: bool = False, key_frames=None,
                    roto_error: float = 0.0, camera_shake: dict | None = None) -> dict:
    """Everything SyntheticScene outputs: ``frames``, ``tracks``, ``keys``,
    ``truth_skeleton``, ``truth_poses``.  With ``poses`` the subject is shown at those
    poses (frame numbers the poses'), the ground truth that re-texturing is measured
    against.

    ``motion_blur``, ``grain``, ``quantise`` degrade the plate (:class:`Realism`);
    ``key_frames`` (default the first frame) picks the frames of ``keys``, the truth
    polygons there and NaN elsewhere; ``roto_error`` offsets the polygons of ``tracks``
    and ``keys`` by that many pixels (negative: inside the part;
    :func:`offset_polygons`), as rough roto would; the truth outputs stay exact.
    ``camera_shake`` (``{"amplitude": px, "roll": degrees, "zoom": percent, "seed":
    n}``, :class:`CameraShake`) moves the camera: the plate is rendered through it,
    ``tracks`` and ``keys`` are in plate coordinates, the truth stays in the reference
    (stabilised) space, and ``truth_camera`` holds each frame's plate -> reference map
    (identity at the scene's first frame; every frame without a shake).
    """
    model = build_scene(scene, length, first_frame, width, height, seed, parts)
    if poses is None:
        truth = scene_poses(model)
    else:
        values = poses_on_scene(model, poses)
        n = len(poses.frames)
        layers = model.constant_layers(n)
        if poses.layers is not None and all(
                f in poses.layers and len(poses.layers[f]) == n for f in model.features):
            layers = {f: np.asarray(poses.layers[f], dtype=np.float64) for f in model.features}
        truth = Poses(values, model.labels, model.skeleton, poses.frames, times=poses.times,
                      layers=layers, annotations=poses.annotations)
    keys = resolve_key_frames(key_frames, truth.frames)
    shake = CameraShake.from_param(camera_shake, seed, first_frame, model.image_size)
    if shake is None:
        H = np.broadcast_to(np.eye(3), (len(truth.frames), 3, 3))
        to_plate = None
    else:
        H = to_plate = shake.homographies(truth.frames)
    # the polygons once: ``keys`` are the noise-free ones, ``tracks`` those plus noise
    polys = scene_polygons(model, truth.values, roto_error, to_plate)
    exact = _scene_tracks_of(model, polys, truth.frames, truth.layers)
    tracks = exact if noise == 0 else _scene_tracks_of(
        model, add_vertex_noise(polys, noise, seed), truth.frames, truth.layers)
    realism = Realism(float(motion_blur), float(grain), bool(quantise), int(seed), shake)
    frames = scene_frames(model, truth.values, truth.frames, truth.layers, realism)
    camera = Camera(truth.frames, int(first_frame), "similarity", model.image_size, H)
    return {"frames": frames, "tracks": tracks, "keys": key_tracks(exact, keys),
            "truth_skeleton": model.skeleton, "truth_poses": truth, "truth_camera": camera}


# ============================================================================ node


class SyntheticScene(Node):
    """A synthetic articulated subject with exact ground truth: plate, tracks, skeleton,
    poses (scenes: metronome, contraption, walker, random_tree; see docs/synthetic.md).

    Given ``poses`` (edited or not) it renders its own subject at those poses, with its
    own textures over its own background, at the poses' frame numbers: the ground truth
    that re-texturing is measured against.
    """

    version = 3
    inputs = (Input("poses", Poses, "optional poses to show the subject at (default: its "
                    "own motion)", optional=True),)
    outputs = (Output("frames", Frames, "the plate: RGBA float32, rendered per frame on request"),
               Output("tracks", Tracks, "tracked polygons of every part (FK of the truth, "
                      "offset by roto_error, plus vertex noise)"),
               Output("keys", Tracks, "key shapes: the polygons at key_frames (offset by "
                      "roto_error, no vertex noise), NaN at every other frame"),
               Output("truth_skeleton", Skeleton, "the true structure (frame 1 = first frame)"),
               Output("truth_poses", Poses, "the true pose vectors (eq. 7.25)"),
               Output("truth_camera", Camera, "per frame the true plate -> reference "
                      "homography (identity at the first frame; every frame when "
                      "locked off)"))
    params = (Param("scene", "str", "metronome", "which subject", choices=SCENES),
              Param("length", "int", 100, "number of frames", min=2, max=100000),
              Param("first_frame", "int", 1001, "frame number of the first frame"),
              Param("width", "int", 960, "image width in pixels", min=64, max=16384),
              Param("height", "int", 540, "image height in pixels", min=64, max=16384),
              Param("noise", "float", 0.0, "std of Gaussian noise added to tracked vertices, "
                    "pixels (the truth stays exact)", min=0.0),
              Param("seed", "int", 0, "random seed of the motion, shapes, colours, noise "
                    "and grain", min=0),
              Param("parts", "int", 6, "number of parts (random_tree only)", min=2, max=40),
              Param("motion_blur", "float", 0.0, "shutter as a fraction of the frame "
                    "interval, centred on the frame time (0 = none, 0.5 = a 180-degree "
                    "shutter)", min=0.0, max=1.0),
              Param("grain", "float", 0.0, "std of Gaussian sensor noise added to the "
                    "display-referred (sRGB) image", min=0.0),
              Param("quantise", "bool", False, "round the display-referred (sRGB) image to "
                    "8 bits, as an 8-bit camera file would (frames stay linear float)"),
              Param("key_frames", "frames", None, "frames of the keys output, e.g. "
                    "\"1001,1051\" (default: the first frame)"),
              Param("roto_error", "float", 0.0, "pixels every polygon of tracks and keys is "
                    "offset outwards (negative: inwards), as rough roto; truth stays exact"),
              Param("camera_shake", "json", None, "a hand-held camera: {\"amplitude\": px, "
                    "\"roll\": degrees, \"zoom\": percent, \"seed\": n} (smooth random "
                    "motion about the first frame; null: locked off); tracks and keys are "
                    "then in plate coordinates, the truth in the reference space",
                    validate=check_camera_shake))

    def compute(self, ctx, poses=None):
        p = ctx.params
        try:
            return synthetic_scene(p["scene"], p["length"], p["first_frame"], p["width"],
                                   p["height"], p["noise"], p["seed"], p["parts"], poses,
                                   motion_blur=p["motion_blur"], grain=p["grain"],
                                   quantise=p["quantise"], key_frames=p["key_frames"],
                                   roto_error=p["roto_error"],
                                   camera_shake=p["camera_shake"])
        except ValueError as e:
            raise ctx.error(str(e)) from None
