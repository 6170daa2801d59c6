"""Camera motion (issue 11): camera files, EXR data windows (overscan), EstimateCamera
against synthetic truth, Stabilise round trips, TransformTracks, and the user errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

import nodegraph as ng
from nodegraph.errors import DataFileError, NodegraphError
from nodegraph.graph.types import Camera, Frames, Image
from nodegraph.io import datafiles, exr
from nodegraph.nodes.camera import (apply_homography, corner_error, estimate_camera,
                                    analysis_gray, stabilise, to_cv, transform_tracks)

ROOT = Path(__file__).resolve().parents[2]
SAMPLES = ROOT / "tests" / "data" / "exr"       # the openexr-images subset shipped with the tests
REAL_PLATE = ROOT / "data" / "jumping_jacks" / "jumping_jacks.mp4"
SHAKE = {"amplitude": 20, "roll": 2, "zoom": 3, "seed": 3}


def _similarity_about_centre(size, tx, ty, roll_deg, zoom_pct):
    w, h = size
    c, s = np.cos(np.radians(roll_deg)), np.sin(np.radians(roll_deg))
    z = 1 + zoom_pct / 100
    A = np.array([[z * c, -z * s], [z * s, z * c]])
    centre = np.array([w / 2, h / 2])
    b = centre - A @ centre + [tx, ty]
    return np.array([[A[0, 0], A[0, 1], b[0]], [A[1, 0], A[1, 1], b[1]], [0, 0, 1.0]])


def _shake(n, size, seed, amplitude=20.0, roll=2.0, zoom=3.0, perspective=0.0):
    """Known smooth plate -> reference homographies, the first the identity."""
    rng = np.random.default_rng(seed)
    t = np.arange(n)

    def smooth(a):
        acc = sum(rng.normal() * np.sin(2 * np.pi * rng.uniform(1, 4) / 100 * t
                                        + rng.uniform(0, 2 * np.pi)) for _ in range(3))
        acc = acc - acc[0]
        return a * acc / max(np.abs(acc).max(), 1e-9)
    tx, ty, rr, zz = smooth(amplitude), smooth(amplitude), smooth(roll), smooth(zoom)
    px, py = smooth(perspective), smooth(perspective)
    H = []
    for i in range(n):
        M = _similarity_about_centre(size, tx[i], ty[i], rr[i], zz[i])
        M[2, :2] = [px[i], py[i]]
        H.append(M)
    return np.array(H)


def _textured_set(width, height, seed=0):
    """A textured float32 RGB 'set' (smooth blobs at several scales) of any size."""
    rng = np.random.default_rng(seed)
    img = np.zeros((height, width, 3), np.float32)
    for scale in (3, 9, 27):
        small = rng.random((height // scale + 2, width // scale + 2, 3)).astype(np.float32)
        img += cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC) / 3
    return np.clip(img, 0.0, 1.0) ** 2.2


def _shaken_frames(world, H, size, margin):
    """Frames of ``world`` seen through plate -> reference ``H`` (the reference frame
    viewing the world at ``margin``)."""
    w, h = size
    T = np.array([[1, 0, margin], [0, 1, margin], [0, 0, 1.0]])
    out = []
    for Hi in H:
        M = to_cv(T @ Hi)
        out.append(cv2.warpPerspective(world, M, (w, h), flags=cv2.INTER_LANCZOS4
                                       | cv2.WARP_INVERSE_MAP))
    return out


def _frames_of(arrays, first=1):
    h, w = arrays[0].shape[:2]
    chans = "RGBA"[:arrays[0].shape[2]] if arrays[0].ndim == 3 else "Y"

    def frame(n):
        a = arrays[n - first]
        return Image({c: np.ascontiguousarray(a[..., k]) for k, c in enumerate(chans)})
    return Frames(range(first, first + len(arrays)), [(c, "float") for c in chans],
                  (0, 0, w, h), frame)


def _errors(est, truth, size):
    return np.array([corner_error(a, b, size) for a, b in zip(est, truth)])


# --------------------------------------------------------------------- camera files


def _camera(n=4, frames=None):
    frames = list(range(1001, 1001 + n)) if frames is None else frames
    H = _shake(len(frames), (320, 180), 1, perspective=1e-5)
    H[2] = np.nan
    return Camera(frames=frames, reference=frames[0], model="homography",
                  image_size=(320, 180), homographies=H)


def test_camera_file_round_trips_exactly_with_null_frames(tmp_path):
    cam = _camera()
    path = tmp_path / "shot.camera.json"
    datafiles.write_camera(str(path), cam)
    doc = json.loads(path.read_text())
    assert doc["format"] == "nodegraph.camera" and doc["reference"] == 1001
    assert doc["homographies"][2] is None and len(doc["homographies"][1]) == 9
    back = datafiles.read_camera(str(path))
    assert back.content_hash() == cam.content_hash()
    assert list(back.registered()) == [True, True, False, True]


def _bad_camera_file(tmp_path, change):
    doc = datafiles.camera_to_json(_camera())
    change(doc)
    path = tmp_path / "bad.camera.json"
    path.write_text(json.dumps(doc))
    return str(path)


@pytest.mark.parametrize("change, message", [
    (lambda d: d["homographies"].__setitem__(1, [1, 2, 3, 2, 4, 6, 0, 0, 0]),
     r"frame 1002: the homography is singular"),
    (lambda d: d["homographies"].__setitem__(3, [1, 0, 0, 0, 1, 0]),
     r"frame 1004: a homography is 9 numbers"),
    (lambda d: d["homographies"].__setitem__(0, [1, 0, 3, 0, 1, 0, 0, 0, 1]),
     r"frame 1001: the reference frame's homography must be the identity"),
    (lambda d: d.__setitem__("reference", 7), r"reference frame 7 is not among"),
    (lambda d: d["homographies"].pop(), r"3 homographies for 4 frames"),
    (lambda d: d.__setitem__("frames", [1001, 1003, 1002, 1004]), r"frame 1002 is out of order"),
    (lambda d: d.__setitem__("model", "fisheye"), r"\"model\" is 'fisheye'"),
])
def test_bad_camera_files_name_file_and_frame(tmp_path, change, message):
    path = _bad_camera_file(tmp_path, change)
    with pytest.raises(DataFileError, match=message) as e:
        datafiles.read_camera(path)
    assert path in str(e.value)


def test_singular_camera_file_exits_2_with_one_line_naming_node_file_frame(tmp_path):
    path = _bad_camera_file(tmp_path, lambda d: d["homographies"].__setitem__(
        1, [1, 2, 3, 2, 4, 6, 0, 0, 0]))
    g = ng.Graph()
    r = g.add("ReadCamera", id="cam", path=path)
    w = g.add("WriteCamera", id="out", path=str(tmp_path / "out.camera.json"))
    g.connect(r, "camera", w, "camera")
    graph = tmp_path / "g.json"
    g.save(str(graph))
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    res = subprocess.run([sys.executable, "-m", "nodegraph.cli", "run", str(graph)],
                         capture_output=True, text=True, env=env)
    assert res.returncode == 2, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, res.stderr
    assert "'cam'" in lines[0] and path in lines[0] and "frame 1002" in lines[0]


# --------------------------------------------------------------------- data windows


def test_overscan_image_writes_and_reads_back_its_data_window(tmp_path):
    rng = np.random.default_rng(3)
    data = (-7, -5, 34, 25)                     # past the display window on every side
    px = {c: rng.random((25, 34)).astype(np.float16) for c in "RGBA"}
    px["id"] = rng.integers(0, 2**32 - 1, (25, 34), dtype=np.uint32)
    for with_uint in (False, True):
        chans = {k: v for k, v in px.items() if with_uint or k != "id"}
        img = Image(chans, {"displayWindow": [0, 0, 20, 15]}, data_window=data)
        path = str(tmp_path / f"o{with_uint}.exr")
        exr.write_exr(path, img)
        head = exr.read_exr_header(path)
        assert head.display_window == (0, 0, 20, 15) and head.data_window == data
        back = exr.read_exr(path, data_window=True)
        assert back.data_window == data
        for k, v in chans.items():
            assert np.array_equal(back.pixels[k], v), k
        # the display-window read crops, as before
        assert np.array_equal(exr.read_exr(path).pixels["R"], px["R"][5:20, 7:27])


@pytest.mark.parametrize("name", ["t03.exr", "t04.exr", "t05.exr"])
def test_sample_plate_with_overscan_round_trips_its_data_window(tmp_path, name):
    # DisplayWindow/t03-t05: the data window (0, 0, 400, 300) reaches past the display
    # window; read, write and read again keeps both windows and every pixel
    src = str(SAMPLES / "DisplayWindow" / name)
    img = exr.read_exr(src, data_window=True)
    out = str(tmp_path / name)
    exr.write_exr(out, img)
    a, b = exr.read_exr_header(src), exr.read_exr_header(out)
    assert (b.display_window, b.data_window) == (a.display_window, a.data_window)
    back = exr.read_exr(out, data_window=True)
    for c in img.channels:
        assert np.array_equal(back.pixels[c], img.pixels[c])


def test_read_images_keeps_overscan_for_writers_and_crops_for_everyone_else(tmp_path):
    rng = np.random.default_rng(0)
    written = {}
    for f in (1, 2):
        img = Image({"R": rng.random((12, 16)).astype(np.float32)},
                    {"displayWindow": [0, 0, 10, 8]}, data_window=(-3, -2, 16, 12))
        exr.write_exr(exr.frame_path(str(tmp_path / "p.####.exr"), f), img)
        written[f] = img.pixels["R"]
    g = ng.Graph()
    r = g.add("ReadImages", path=str(tmp_path / "p.####.exr"))
    w = g.add("WriteImages", path=str(tmp_path / "out" / "c.####.exr"))
    g.connect(r, "frames", w, "frames")
    frames = g.evaluate(r, "frames")
    assert frames.frame(1).shape == (8, 10) and frames.frame(1).data_window is None
    assert frames.frame(1, overscan=True).data_window == (-3, -2, 16, 12)
    g.run(progress=False)
    head = exr.read_exr_header(str(tmp_path / "out" / "c.0002.exr"))
    assert head.data_window == (-3, -2, 16, 12) and head.display_window == (0, 0, 10, 8)
    # the overscan pixels themselves, as WriteImages' default half colour
    out = exr.read_exr(str(tmp_path / "out" / "c.0002.exr"), data_window=True)
    assert np.array_equal(out.pixels["R"], written[2].astype(np.float16))
    assert np.array_equal(frames.frame(2).pixels["R"], written[2][2:10, 3:13])


# --------------------------------------------------------------------- Stabilise


def _psnr(a, b):
    mse = float(((a - b) ** 2).mean())
    return 10 * np.log10(1.0 / mse)


def test_stabilise_then_invert_gives_back_the_plate_with_overscan_kept():
    size = (200, 120)
    H = _shake(6, size, 4, amplitude=12, roll=2, zoom=3, perspective=2e-5)
    plate = _frames_of(_shaken_frames(_textured_set(260, 180, 1), H, size, 30))
    cam = Camera(plate.frame_numbers, 1, "homography", size, H)
    stab = stabilise(plate, cam)
    back = stabilise(stab, cam, invert=True)
    for n in (2, 4, 6):
        s = stab.frame(n, overscan=True)
        x, y, w, h = s.data_window
        # the data window holds the whole warped plate, past the display window
        corners = apply_homography(H[n - 1], [[0, 0], [200, 0], [200, 120], [0, 120]])
        assert x <= corners[:, 0].min() and x + w >= corners[:, 0].max()
        assert y <= corners[:, 1].min() and y + h >= corners[:, 1].max()
        assert (x < 0 or y < 0 or x + w > 200 or y + h > 120)
        outside = np.ones((h, w), bool)
        outside[max(0, -y):max(0, -y) + 120, max(0, -x):max(0, -x) + 200] = False
        assert np.abs(s.pixels["G"])[outside].max() > 0.05     # overscan pixels present
        assert stab.frame(n).shape == (120, 200)                # display-window view
        got = back.frame(n).stack(list("RGB"))
        assert _psnr(got, plate.frame(n).stack(list("RGB"))) >= 40.0, n


def test_invert_of_frames_without_overscan_is_filled_from_the_plate():
    # an edit in the stabilised space that keeps only the display window (Retexture):
    # inverted, the plate's corners the reference space does not cover come from fill
    size = (200, 120)
    H = _shake(4, size, 6, amplitude=12, roll=2, zoom=3)
    plate = _frames_of(_shaken_frames(_textured_set(260, 180, 3), H, size, 30))
    cam = Camera(plate.frame_numbers, 1, "homography", size, H)
    stab = stabilise(plate, cam)
    cropped = stab.derive(lambda n: stab.frame(n))          # display window only
    bare = stabilise(cropped, cam, invert=True).frame(4).stack(list("RGB"))
    filled = stabilise(cropped, cam, invert=True, fill=plate).frame(4).stack(list("RGB"))
    want = plate.frame(4).stack(list("RGB"))
    assert (bare.max(axis=2) == 0).mean() > 0.01          # black where nothing was
    assert _psnr(filled, want) >= 35.0 and _psnr(filled, want) > _psnr(bare, want) + 10


def test_stabilise_aligns_the_background_with_the_reference():
    size = (200, 120)
    H = _shake(3, size, 5, amplitude=10)
    plate = _frames_of(_shaken_frames(_textured_set(260, 180, 2), H, size, 30))
    stab = stabilise(plate, Camera(plate.frame_numbers, 1, "homography", size, H))
    ref = plate.frame(1).stack(list("RGB"))[20:-20, 20:-20]
    assert _psnr(stab.frame(3).stack(list("RGB"))[20:-20, 20:-20], ref) >= 35.0


def test_camera_not_covering_the_plate_and_invert_of_null_frame_name_node_and_frame():
    size = (64, 48)
    plate = _frames_of([np.ones((48, 64, 3), np.float32)] * 4)
    H = np.stack([np.eye(3)] * 3)
    cam = Camera([1, 2, 3], 1, "homography", size, H)
    with pytest.raises(NodegraphError, match=r"node 'st' \(Stabilise\).*no frame 4"):
        stabilise(plate, cam, node="st")
    with pytest.raises(NodegraphError, match=r"node 'st' \(Stabilise\).*for 32x48"):
        stabilise(plate, Camera(range(1, 5), 1, "homography", (32, 48),
                                np.stack([np.eye(3)] * 4)), node="st")
    H = np.stack([np.eye(3)] * 4)
    H[2] = np.nan
    inv = stabilise(plate, Camera([1, 2, 3, 4], 1, "homography", size, H), True, "st")
    with pytest.raises(NodegraphError, match=r"node 'st' \(Stabilise\): frame 3 was not "
                                             "registered"):
        inv.frame(3)
    assert inv.frame(2).shape == (48, 64)


# --------------------------------------------------------------------- TransformTracks


def test_transform_tracks_round_trips_and_drops_unregistered_frames():
    g = ng.Graph()
    s = g.add("SyntheticScene", scene="metronome", length=6, width=160, height=96)
    tracks = g.evaluate(s, "tracks")
    H = _shake(6, (160, 96), 2, perspective=1e-5)
    H[4] = np.nan
    cam = Camera(tracks.frames, int(tracks.frames[0]), "homography", (160, 96), H)
    fwd, lost = transform_tracks(tracks, cam)
    assert lost == [int(tracks.frames[4])]
    back, _ = transform_tracks(fwd, cam, invert=True)
    for f in tracks.features:
        p = tracks.polygons[f]
        assert np.isnan(fwd.polygons[f][4]).all()
        keep = [0, 1, 2, 3, 5]
        assert np.allclose(back.polygons[f][keep], p[keep], atol=1e-9)
        assert np.allclose(fwd.polygons[f][3], apply_homography(H[3], p[3]))


# --------------------------------------------------------------------- EstimateCamera


def _estimate_scene(scene, n, use_tracks, width=320, height=180, **est):
    g = ng.Graph()
    s = g.add("SyntheticScene", scene=scene, length=n, width=width, height=height,
              camera_shake=SHAKE)
    e = g.add("EstimateCamera", id="cam", **est)
    g.connect(s, "frames", e, "plate")
    if use_tracks:
        g.connect(s, "keys" if use_tracks == "keys" else "tracks", e, "tracks")
    cam = g.evaluate(e, "camera")
    truth = g.evaluate(s, "truth_camera")
    return _errors(cam.homographies, truth.homographies, (width, height)), cam


@pytest.mark.parametrize("use_tracks, limit", [(False, 0.2), (True, 0.1)],
                         ids=["background-only", "tracks-masked"])
def test_estimate_camera_on_a_short_shaken_walker(use_tracks, limit):
    err, cam = _estimate_scene("walker", 8, use_tracks)
    assert cam.registered().all() and err[0] == 0.0
    assert err.mean() <= limit, err


def test_estimate_camera_with_key_shapes_at_one_frame_only():
    """Key shapes (the subject drawn at its first frame only, what a user has before
    tracking) mask it there; in the other frames nothing says where it is, and their
    registration stays robust to it.  (Registered without robust weights wherever a
    foreground was given, the walker's frames failed the correlation test from the
    10th on: 55 of 100 not registered at 480x270.)"""
    err, cam = _estimate_scene("walker", 30, "keys")
    assert cam.registered().all(), np.nonzero(~cam.registered())[0]
    assert err.mean() <= 0.2, err


@pytest.mark.slow
@pytest.mark.parametrize("scene", ["walker", "contraption"])
@pytest.mark.parametrize("use_tracks, limit", [(False, 0.2), (True, 0.1)],
                         ids=["background-only", "tracks-masked"])
def test_estimate_camera_on_100_shaken_frames(scene, use_tracks, limit):
    err, cam = _estimate_scene(scene, 100, use_tracks)
    assert cam.registered().all()
    assert err.mean() <= limit, (scene, err.mean(), err.max())


def test_estimate_camera_models_on_a_textured_set():
    size = (240, 140)
    world = _textured_set(320, 220, 7)
    for model, H in (("translation", _shake(5, size, 1, 12, 0, 0)),
                     ("similarity", _shake(5, size, 2, 12, 2, 3)),
                     ("affine", _shake(5, size, 3, 12, 2, 3)),
                     ("homography", _shake(5, size, 4, 12, 2, 3, perspective=3e-5))):
        frames = _shaken_frames(world, H, size, 40)
        grays = [analysis_gray(Image({c: f[..., k] for k, c in enumerate("RGB")}))
                 for f in frames]
        est, _ = estimate_camera(grays, model=model)
        assert _errors(est, H, size).mean() < 0.05, model


def test_a_pan_away_and_back_returns_to_the_same_matrices():
    # 30 frames panning 160 px right and back: the reference leaves the view, key frames
    # take over, and the return registers against the reference again (no drift)
    size = (160, 100)
    world = _textured_set(420, 160, 9)
    t = np.arange(30)
    H = np.stack([_similarity_about_centre(size, 160 * np.sin(np.pi * i / 29), 0, 0, 0)
                  for i in t])
    frames = _shaken_frames(world, H, size, 30)
    grays = [analysis_gray(Image({c: f[..., k] for k, c in enumerate("RGB")})) for f in frames]
    est, _ = estimate_camera(grays, model="homography")
    err = _errors(est, H, size)
    assert np.isfinite(err).all()
    assert err[-1] < 0.05 and err.max() < 0.3, err


def test_a_part_of_the_set_that_moves_on_its_own_does_not_steer_the_camera():
    # a third of the set wobbles by up to 1.5 px each frame, leaf by leaf (foliage in
    # the wind): the robust weights and the stable-background pass keep it out
    size = (200, 120)
    world = _textured_set(260, 180, 5)
    rng = np.random.default_rng(1)
    H = _shake(10, size, 7, 6, 1, 1)
    gx, gy = np.meshgrid(np.arange(260, dtype=np.float32), np.arange(180, dtype=np.float32))
    frames = []
    for Hi in H:
        d = cv2.resize(rng.uniform(-1.5, 1.5, (2, 23, 33)).astype(np.float32).transpose(1, 2, 0),
                       (260, 180), interpolation=cv2.INTER_CUBIC)
        moved = world.copy()
        wobble = cv2.remap(world, gx + d[..., 0], gy + d[..., 1], cv2.INTER_LINEAR)
        moved[:, 170:] = wobble[:, 170:]
        frames.append(_shaken_frames(moved, [Hi], size, 30)[0])
    grays = [analysis_gray(Image({c: f[..., k] for k, c in enumerate("RGB")})) for f in frames]
    est, _ = estimate_camera(grays)
    err = _errors(est, H, size)
    assert err.mean() < 0.1, err


def test_unregistrable_frames_are_null_with_one_warning():
    size = (160, 100)
    world = _textured_set(220, 160, 11)
    H = _shake(5, size, 3, 8, 1, 1)
    frames = _shaken_frames(world, H, size, 30)
    frames[3] = np.random.default_rng(0).random(frames[3].shape).astype(np.float32)
    plate = _frames_of(frames)
    from nodegraph.nodes.camera import EstimateCamera

    class Ctx:
        params = {"model": "homography", "reference": None, "dilate": 8.0,
                  "mask_channel": "A", "min_correlation": 0.8, "analysis_width": 1024}
        warnings = []

        def warn(self, msg):
            self.warnings.append(msg)

        def error(self, msg):
            return NodegraphError(msg)
    ctx = Ctx()
    cam = EstimateCamera().compute(ctx, plate)["camera"]
    assert list(cam.registered()) == [True, True, True, False, True]
    assert len(ctx.warnings) == 1 and "4" in ctx.warnings[0]
    assert ctx.warnings[0].endswith("(null in the camera): 4"), ctx.warnings[0]
    assert _errors(cam.homographies[[0, 1, 2, 4]], H[[0, 1, 2, 4]], size).max() < 0.05


# --------------------------------------------------------------------- the real plate


def _decode(path, limit=None, step=1):
    av = pytest.importorskip("av")
    out = []
    with av.open(str(path)) as c:
        for i, frame in enumerate(c.decode(video=0)):
            if limit is not None and len(out) >= limit:
                break
            if i % step == 0:
                out.append(frame.to_ndarray(format="rgb24").astype(np.float32) / 255.0)
    return out


@pytest.mark.skipif(not REAL_PLATE.exists(), reason="the real plate is absent")
def test_locked_off_real_plate_is_the_identity_and_a_known_shake_is_recovered():
    rgb = _decode(REAL_PLATE, limit=36)[::7]            # 6 frames spread over 36
    # downscale for the fast test: quarter-area
    rgb = [cv2.resize(a, (a.shape[1] // 2, a.shape[0] // 2), interpolation=cv2.INTER_AREA)
           for a in rgb]
    h, w = rgb[0].shape[:2]
    grays = [analysis_gray(Image({c: a[..., k] for k, c in enumerate("RGB")})) for a in rgb]
    est, _ = estimate_camera(grays)
    err = _errors(est, [np.eye(3)] * len(est), (w, h))
    assert np.isfinite(err).all() and err.max() <= 0.3, err
    # the same frames through a known shake (the test applies it, cropping a margin)
    m = 24
    H = _shake(len(rgb), (w - 2 * m, h - 2 * m), 6, amplitude=10, roll=1, zoom=2)
    shaken = [_shaken_frames(a, [Hi], (w - 2 * m, h - 2 * m), m)[0] for a, Hi in zip(rgb, H)]
    grays = [analysis_gray(Image({c: a[..., k] for k, c in enumerate("RGB")})) for a in shaken]
    est, _ = estimate_camera(grays)
    err = _errors(est, H, (w - 2 * m, h - 2 * m))
    assert np.isfinite(err).all() and err.mean() <= 0.3, err


# --------------------------------------------------------------------- end to end


def _builder():
    import importlib.util
    spec = importlib.util.spec_from_file_location("build_examples",
                                                  ROOT / "graphs" / "build_examples.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _joints(skeleton):
    return ({(j.parent, j.child): j.pivot for t in skeleton.trees for j in t.joints},
            sorted(t.root for t in skeleton.trees))


def _check_handheld(g, out_id, truth_id, frames):
    """The stabilised analysis recovers the locked-off walker's skeleton, and the
    exaggerated frames put back into the moving camera match SyntheticScene rendering
    the exaggerated poses under the same camera inside the subject's matte."""
    found, roots = _joints(g.evaluate("structure", "skeleton"))
    truth, true_roots = _joints(g.evaluate("scene", "truth_skeleton"))
    assert roots == true_roots and set(found) == set(truth)
    errs = {k[1]: float(np.linalg.norm(found[k] - truth[k])) for k in truth}
    print("pivot errors (px):", {k: round(v, 3) for k, v in errs.items()})
    assert max(errs.values()) <= 1.5
    out, ref = g.evaluate(out_id, "frames"), g.evaluate(truth_id, "frames")
    values = []
    for f in frames:
        o, r = out.frame(f), ref.frame(f)
        inside = np.asarray(o.pixels["subject.matte"]) > 0
        d = (o.stack(list("RGB")) - r.stack(list("RGB")))[inside]
        values.append(10 * np.log10(1.0 / float((d ** 2).mean())))
    print("exaggerated under the camera, PSNR inside the matte (dB):", np.round(values, 1))
    assert min(values) >= 30.0


def test_handheld_walker_end_to_end_small():
    be = _builder()
    g = ng.Graph()
    be.handheld(g, length=40, width=480, height=270)
    ex = g.add("Exaggerate", id="exaggerate", factor=1.5)
    g.connect("fit", "poses", ex, "poses")
    rt = g.add("Retexture", id="retexture")
    for src, port, dst in (("stabilise", "frames", "plate"),
                           ("stabilised_tracks", "tracks", "tracks"),
                           (ex, "poses", "poses"), ("background", "image", "background")):
        g.connect(src, port, rt, dst)
    back = g.add("Stabilise", id="unstabilise", invert=True)
    g.connect(rt, "frames", back, "frames")
    g.connect("camera", "camera", back, "camera")
    truth = g.add("SyntheticScene", id="truth", scene="walker", length=40, width=480,
                  height=270, camera_shake=be.HANDHELD)
    g.connect(ex, "poses", truth, "poses")
    _check_handheld(g, back, truth, [1006, 1021, 1036])


@pytest.mark.slow
def test_walker_handheld_graph_end_to_end(tmp_path):
    import shutil
    src = ROOT / "graphs" / "walker_handheld.json"
    path = tmp_path / "walker_handheld.json"
    shutil.copy(src, path)
    g = ng.load(str(path), cache_dir=str(tmp_path / "cache"))
    truth = g.add("SyntheticScene", id="truth", scene="walker", length=100,
                  camera_shake=_builder().HANDHELD)
    g.connect("exaggerate", "poses", truth, "poses")
    _check_handheld(g, "unstabilise", truth, [1010, 1050, 1090])
    # the same cache: the run writes the frame from the analysis already done
    stats = ng.run(str(path), frames="1050", progress=False, cache_dir=str(tmp_path / "cache"))
    assert ("write", 1050) in stats.written
    head = exr.read_exr_header(str(tmp_path / "out" / "walker_handheld" /
                                   "walker_handheld.1050.exr"))
    assert head.display_window == (0, 0, 960, 540)


@pytest.mark.slow
@pytest.mark.skipif(not REAL_PLATE.exists(), reason="the real plate is absent")
def test_every_frame_of_the_locked_off_real_plate_and_a_known_shake():
    rgb = _decode(REAL_PLATE)
    h, w = rgb[0].shape[:2]
    grays = [analysis_gray(Image({c: a[..., k] for k, c in enumerate("RGB")})) for a in rgb]
    est, _ = estimate_camera(grays)
    err = _errors(est, [np.eye(3)] * len(est), (w, h))
    print(f"locked-off real plate, {len(err)} frames: mean {err.mean():.3f} px, "
          f"max {err.max():.3f} px from the identity")
    assert np.isfinite(err).all() and err.max() <= 0.3
    m = 40
    size = (w - 2 * m, h - 2 * m)
    H = _shake(len(rgb), size, 8, amplitude=20, roll=2, zoom=3)
    shaken = [_shaken_frames(a, [Hi], size, m)[0] for a, Hi in zip(rgb, H)]
    grays = [analysis_gray(Image({c: a[..., k] for k, c in enumerate("RGB")})) for a in shaken]
    est, _ = estimate_camera(grays)
    err = _errors(est, H, size)
    print(f"real plate under a known shake: mean {err.mean():.3f} px, max {err.max():.3f}")
    assert np.isfinite(err).all() and err.mean() <= 0.3
