"""A farm gives the same frame wherever it renders it (issue 12 item 4).

The edited polygons behind ``subject.matte`` were computed by BLAS (``refs @ A.T``,
``A_p @ R``), whose kernels round differently by CPU, kernel and thread partitioning
(FMA or not); one ulp in a vertex is one float ulp in an exact-coverage pixel.  They
now go through :mod:`nodegraph.nodes.affine`, a fixed order of single-rounded numpy
operations.  Fast tests pin that order against plain Python floats and across
OpenBLAS thread counts; the slow test renders 1920x1080 walker frames by every
backend and compares the EXRs bit for bit.
"""

from __future__ import annotations

import ctypes
import glob
import os

import numpy as np
import pytest

import nodegraph as ng
from nodegraph.nodes import pose as P
from nodegraph.nodes.affine import affine_points, matmul2, matvec2


def test_affine_functions_are_the_python_float_expression_bit_for_bit():
    rng = np.random.default_rng(4)
    A = rng.normal(size=(6, 2, 2)) * 3
    B = rng.normal(size=(6, 2, 2))
    b = rng.normal(size=(6, 2)) * 500
    pts = rng.normal(size=(9, 2)) * 700
    got = affine_points(A, b, pts)
    M = matmul2(A, B)
    v = matvec2(A, b)
    for f in range(6):
        a = A[f].tolist()
        for k, (x, y) in enumerate(pts.tolist()):     # Python floats: one rounding each
            assert got[f, k, 0] == (a[0][0] * x + a[0][1] * y) + b[f, 0]
            assert got[f, k, 1] == (a[1][0] * x + a[1][1] * y) + b[f, 1]
        for i in range(2):
            assert v[f, i] == a[i][0] * b[f, 0] + a[i][1] * b[f, 1]
            for k in range(2):
                assert M[f, i, k] == a[i][0] * B[f, 0, k] + a[i][1] * B[f, 1, k]
    assert np.allclose(got, np.einsum("fij,vj->fvi", A, pts) + b[:, None])


def _openblas_set_threads():
    """numpy's OpenBLAS ``set_num_threads``, or None where it cannot be found."""
    libs = glob.glob(os.path.join(os.path.dirname(np.__file__), os.pardir, "numpy.libs",
                                  "libscipy_openblas*.so"))
    for path in libs:
        lib = ctypes.CDLL(path)
        for name in ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads",
                     "openblas_set_num_threads"):
            fn = getattr(lib, name, None)
            if fn is not None:
                return lambda n, fn=fn: fn(ctypes.c_int(n))
    return None


def test_edited_polygons_do_not_depend_on_blas_threads():
    """The edited polygons a Retexture worker derives (forward kinematics of the
    walker's poses, then each feature's affine map of its reference) are the same
    bits with OpenBLAS on 1, 2 or 4 threads."""
    set_threads = _openblas_set_threads()
    if set_threads is None:
        pytest.skip("numpy's OpenBLAS not found")
    from nodegraph.nodes.synthetic import build_scene, scene_poses
    poses = scene_poses(build_scene("walker", length=40, width=1920, height=1080))
    sk = poses.skeleton
    results = []
    try:
        for n in (1, 2, 4):
            set_threads(n)
            polys = {}
            for tree in sk.trees:
                for f, (A, b) in P.tree_transforms(sk, tree, poses.values, poses.labels).items():
                    polys[f] = np.stack([affine_points(A[k], b[k], sk.features[f].reference)
                                         for k in range(len(A))]).tobytes()
            results.append(polys)
    finally:
        set_threads(os.cpu_count() or 1)
    assert results[0] == results[1] == results[2]


def walker_render_graph(folder):
    """The issue's case: a 1920x1080 walker (24 frames, tracker noise 0.5 px),
    analysed, exaggerated and re-textured to EXR, wired as graphs/build_examples.py
    wires walker_exaggerate."""
    import importlib.util
    spec = importlib.util.spec_from_file_location(
        "build_examples", os.path.join(os.path.dirname(__file__), "..", "graphs",
                                       "build_examples.py"))
    builder = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(builder)
    os.makedirs(folder, exist_ok=True)
    g = ng.Graph()
    sc, fit, bg = builder.analysis(g, "walker", length=24, width=1920, height=1080, noise=0.5)
    ex = g.add("Exaggerate", id="exaggerate", factor=2.0)
    g.connect(fit, "poses", ex, "poses")
    rt = builder.add_retexture(g, sc, sc, ex, bg)
    w = g.add("WriteImages", id="write", path="out/w.####.exr", compression="zip")
    g.connect(rt, "frames", w, "frames")
    return g.save(os.path.join(folder, "graph.json"))


@pytest.mark.slow
def test_1920x1080_frames_are_bit_identical_across_backends(tmp_path):
    import warnings
    from nodegraph.io import exr
    pytest.importorskip("distributed")
    # two frames: jobs=2 gives each worker one, which is what can differ
    frames = "1019-1020"
    cache = str(tmp_path / "cache")               # the analysis once, shared
    pixels = {}
    for name, kw in (("jobs1", dict(jobs=1)), ("jobs2", dict(jobs=2)),
                     ("dask", dict(scheduler="local:2"))):
        path = walker_render_graph(tmp_path / name)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ng.run(path, frames=frames, cache_dir=cache, progress=False, **kw)
        out = tmp_path / name / "out"
        pixels[name] = {}
        for f in sorted(os.listdir(out)):
            if f.endswith(".exr") and not f.startswith("."):
                img = exr.read_exr(str(out / f))
                assert img.pixels["subject.matte"].shape == (1080, 1920)
                pixels[name][f] = {k: np.asarray(v).tobytes() for k, v in img.pixels.items()}
    assert len(pixels["jobs1"]) == 2
    assert pixels["jobs1"] == pixels["jobs2"] == pixels["dask"]
