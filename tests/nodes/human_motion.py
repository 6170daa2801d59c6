"""Human-like test motion for structure recovery (issue 12 item 2): tracks only.

A side-on walker as motion capture projected to the sagittal plane gives it: seven
parts (torso, head, thigh, shin, foot, upper arm, forearm), each reported as an ideal
LCAT tracker would (the best similarity of its reference polygon to where its vertices
are, frame by frame) plus a little vertex noise.  What makes it hard, as on real people:

* the torso bends: its lower vertices move with the pelvis, its upper ones with a chest
  that turns a few degrees about a spine point, so the torso polygon is not rigid and
  neither the hip nor the shoulder is a static point of the tracked torso;
* the neck is nearly rigid: the head turns only a couple of degrees on the chest;
* the head polygon does not touch the torso's (a roto artist leaves the neck out).

:func:`walk_tracks` returns the Tracks and the joints a doll of these parts should have,
at frame 1 (world pixels), as ``{(parent, child): pivot}``.  :func:`landmark_tracks`
gives the real motion next to it: the jumping-jacks landmark tracks and their joints.
"""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys

import numpy as np

from nodegraph.io.datafiles import read_tracks

from nodegraph.graph.types import Tracks

JJ = pathlib.Path(__file__).resolve().parents[2] / "data" / "jumping_jacks"


def landmark_tracks(out_dir):
    """The jumping-jacks roto carried by the detector's landmarks (ideal LCAT tracks of
    real motion, data/jumping_jacks/landmark_tracks.py, written into ``out_dir``) and
    the joints the doll should have (data/jumping_jacks/README.md), as
    ``(tracks, {frozenset((parent, child)): pivot})``."""
    out = pathlib.Path(out_dir)
    subprocess.run([sys.executable, str(JJ / "landmark_tracks.py"),
                    str(JJ / "jumping_jacks.keys.tracks.json"),
                    str(JJ / "jumping_jacks.landmarks.json"), str(out / "lm.tracks.json"),
                    "--truth", str(out / "lm.truth.json")], check=True)
    truth = json.loads((out / "lm.truth.json").read_text())
    return read_tracks(str(out / "lm.tracks.json")), {
        frozenset((j["parent"], j["child"])): np.array(j["pivot"]) for j in truth["joints"]}


def _rot(angle):
    return np.exp(1j * np.asarray(angle, float))


def _limb(length: float, width: float, cap: float) -> np.ndarray:
    """A limb hexagon along +y (down) from its upper joint at 0, complex vertices:
    it reaches ``cap`` past each joint, as roto polygons overlap at the joints."""
    h = width / 2
    return np.array([-h - cap * 1j, -h * 1.1 + length / 2 * 1j, -h * 0.9 + (length + cap) * 1j,
                     h * 0.9 + (length + cap) * 1j, h * 1.1 + length / 2 * 1j, h - cap * 1j])


#: reference shapes in each part's own frame (complex, y down); the torso's vertices are
#: split between the pelvis frame (origin at the hip) and the chest frame (origin at the
#: spine point, 45 px above the hip)
TORSO_PELVIS = np.array([-20 + 14j, 20 + 14j, 23 - 45j, -23 - 45j])      # hip frame
TORSO_CHEST = np.array([26 - 50j, -26 - 50j])                           # spine frame
SPINE = -45j          # spine point in the pelvis frame
# in the chest frame (x forward): the shoulder joint a little in front of the spine;
# the head nods about the top of the neck (the atlas), some 17 px above the shoulder,
# inside the skull's outline, whose bottom (the jaw) the roto stops short of the torso
SHOULDER = 4 - 45j
NECK = -2 - 62j
HEAD = 22 * np.exp(1j * np.linspace(0, 2 * np.pi, 9)[:-1]) - 14j       # head frame
THIGH = _limb(80, 30, 8)
SHIN = _limb(75, 24, 8)
FOOT = np.array([-8 - 6j, 34 + 2j, 36 + 14j, -10 + 14j, -12 + 4j])       # ankle frame
UPPER_ARM = _limb(58, 20, 7)
FOREARM = _limb(52, 17, 7)


def _similarity_fit(ref: np.ndarray, obs: np.ndarray) -> np.ndarray:
    """The best similarity image of ``ref`` onto ``obs`` (frames, n): an ideal LCAT."""
    rc, oc = ref - ref.mean(), obs - obs.mean(axis=1, keepdims=True)
    a = (oc @ np.conj(rc)) / np.vdot(rc, rc).real
    return a[:, None] * rc[None] + obs.mean(axis=1, keepdims=True)


def walk_tracks(frames: int = 120, period: float = 40.0, noise: float = 0.3, seed: int = 0,
                first_frame: int = 1001, spine_deg: float = 5.0, neck_deg: float = 2.0):
    """The walker's tracks and its truth joints (see the module docstring).

    Gait per phase s = 2 pi t / period: hip flexion 25 deg, knee flexion 5-65 deg,
    ankle 12 deg, shoulder 22 deg against the leg, elbow 15-45 deg, the chest turning
    ``spine_deg`` and the head ``neck_deg`` on it, the pelvis tilting 3 deg and bobbing
    4 px while it walks 2.2 px a frame.  Returns ``(tracks, truth)``.
    """
    rng = np.random.default_rng(seed)
    t = np.arange(frames)
    s = 2 * np.pi * t / period
    hip = (140 + 2.2 * t) + 1j * (150 + 4 * np.cos(2 * s))
    pelvis = _rot(np.radians(3) * np.sin(s + 0.4))
    chest = pelvis * _rot(np.radians(spine_deg) * np.sin(s + 1.1))
    head = chest * _rot(np.radians(neck_deg) * np.sin(s + 2.0))
    # limb angles from "straight down", positive = swung forward (+x)
    thigh = pelvis * _rot(-np.radians(25) * np.sin(s))
    shin = thigh * _rot(np.radians(35 + 30 * np.sin(s - 1.2)))
    foot = shin * _rot(-np.radians(12) * np.sin(s + 0.5))
    upper = chest * _rot(np.radians(22) * np.sin(s))
    fore = upper * _rot(-np.radians(30 + 15 * np.sin(s - 0.8)))

    spine_w = hip + pelvis * SPINE
    shoulder_w = spine_w + chest * SHOULDER
    neck_w = spine_w + chest * NECK
    knee_w = hip + thigh * 80j
    ankle_w = knee_w + shin * 75j
    elbow_w = shoulder_w + upper * 58j

    def place(origin, frame, shape):
        return origin[:, None] + frame[:, None] * shape[None, :]

    true_polys = {
        "torso": np.concatenate([place(hip, pelvis, TORSO_PELVIS),
                                 place(spine_w, chest, TORSO_CHEST)], axis=1),
        "head": place(neck_w, head, HEAD),
        "thigh": place(hip, thigh, THIGH),
        "shin": place(knee_w, shin, SHIN),
        "foot": place(ankle_w, foot, FOOT),
        "upper_arm": place(shoulder_w, upper, UPPER_ARM),
        "forearm": place(elbow_w, fore, FOREARM),
    }
    polygons = {}
    for name, z in true_polys.items():
        tracked = _similarity_fit(z[0], z)          # an ideal LCAT of the frame-0 shape
        xy = np.stack([tracked.real, tracked.imag], -1)
        polygons[name] = xy + rng.normal(0, noise, xy.shape)
    layers = {"torso": 3, "head": 3, "thigh": 2, "shin": 2, "foot": 2, "upper_arm": 4,
              "forearm": 4}
    tracks = Tracks(polygons=polygons,
                    layers={n: np.full(frames, float(layers[n])) for n in polygons},
                    frames=np.arange(first_frame, first_frame + frames),
                    image_size=(640, 360))
    xy = lambda z: np.array([z.real, z.imag])
    truth = {("torso", "thigh"): xy(hip[0]), ("thigh", "shin"): xy(knee_w[0]),
             ("shin", "foot"): xy(ankle_w[0]), ("torso", "upper_arm"): xy(shoulder_w[0]),
             ("upper_arm", "forearm"): xy(elbow_w[0]), ("torso", "head"): xy(neck_w[0])}
    return tracks, truth
