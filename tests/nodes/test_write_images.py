"""WriteImages' pixel types (half colour and mattes, other channels as they are) and
its preview-only sequences."""

from __future__ import annotations

import numpy as np
import pytest

import nodegraph as ng
from nodegraph.graph.types import Frames, Image
from nodegraph.io.exr import read_exr, read_exr_header, read_output_hash
from nodegraph.nodes.sinks import HALF_MAX, written_pixel_type

W, H = 32, 18
CHANNELS = [("R", "float"), ("G", "float"), ("B", "float"), ("A", "float"),
            ("subject.matte", "float"), ("Z", "float"), ("id", "uint"),
            ("diffuse.R", "float"), ("N.x", "half")]


class Frame:
    def __call__(self, n):
        ramp = np.linspace(0, 1, W * H, dtype=np.float32).reshape(H, W) * n
        px = {name: (np.arange(W * H, dtype=np.uint32).reshape(H, W) + 5000
                     if t == "uint" else ramp.astype(np.float16 if t == "half" else np.float32))
              for name, t in CHANNELS}
        px["R"] = px["R"].copy()
        px["R"][0, :3] = (70000.0, -1e6, np.nan)          # beyond half, and NaN
        px["Z"] = px["Z"] + 2049.0                        # a depth half cannot hold
        return Image(px)


def write(tmp_path, frames, **params):
    from nodegraph.graph.evaluate import Evaluator
    g = ng.Graph(base_dir=str(tmp_path))
    g.add("WriteImages", id="w", **params)
    ev = Evaluator(g, progress=False)
    ctx = ev.context("w")
    node = g.node_type("w")()
    node.frames_to_write(ctx, frames)
    return [node.write_frame(ctx, n, frames) for n in frames.frame_numbers]


@pytest.fixture
def frames():
    return Frames([1, 2], CHANNELS, (0, 0, W, H), Frame())


def test_colour_and_mattes_are_half_by_default_the_rest_keep_their_type(tmp_path, frames):
    write(tmp_path, frames, path="out/f.####.exr")
    header = read_exr_header(str(tmp_path / "out" / "f.0002.exr"))
    types = dict(header.channels)
    assert types == {"R": "half", "G": "half", "B": "half", "A": "half",
                     "subject.matte": "half", "diffuse.R": "half", "Z": "float",
                     "id": "uint", "N.x": "half"}
    img = read_exr(str(tmp_path / "out" / "f.0002.exr"), 2)
    src = frames.frame(2)
    assert img.pixels["R"][0, 0] == HALF_MAX and img.pixels["R"][0, 1] == -HALF_MAX
    assert np.isnan(img.pixels["R"][0, 2])
    np.testing.assert_array_equal(img.pixels["G"], src.pixels["G"].astype(np.float16))
    np.testing.assert_array_equal(img.pixels["Z"], src.pixels["Z"])      # 2049 + ramp
    np.testing.assert_array_equal(img.pixels["id"], src.pixels["id"])


def test_float_on_request(tmp_path, frames):
    write(tmp_path, frames, path="out/f.####.exr", pixel_type="float")
    types = dict(read_exr_header(str(tmp_path / "out" / "f.0001.exr")).channels)
    assert types["R"] == types["subject.matte"] == "float" and types["id"] == "uint"
    assert types["N.x"] == "half"                    # not colour: kept as it came
    img = read_exr(str(tmp_path / "out" / "f.0001.exr"), 1)
    assert img.pixels["R"][0, 0] == 70000.0


def test_the_rule(tmp_path):
    assert written_pixel_type("subject.matte", "float", "half") == "half"
    assert written_pixel_type("beauty.A", "float", "half") == "half"
    assert written_pixel_type("depth.Z", "float", "half") == "float"
    assert written_pixel_type("P.x", "float", "half") == "float"
    assert written_pixel_type("R", "uint", "half") == "uint"
    assert written_pixel_type("R", "half", "float") == "float"


def test_a_png_path_writes_stamped_previews_only_and_resumes(tmp_path, frames):
    assert write(tmp_path, frames, path="prev/p.####.png") == ["written", "written"]
    out = sorted(p.name for p in (tmp_path / "prev").iterdir())
    assert out == ["p.0001.png", "p.0002.png"]
    assert read_output_hash(str(tmp_path / "prev" / "p.0001.png"))
    assert write(tmp_path, frames, path="prev/p.####.png") == ["skipped", "skipped"]


def test_a_png_path_with_a_preview_is_refused(tmp_path, frames):
    with pytest.raises(ng.NodegraphError, match="param 'preview'"):
        write(tmp_path, frames, path="prev/p.####.png", preview="x/p.####.png")
    with pytest.raises(ng.NodegraphError, match=".png/.jpg previews only"):
        ng.Graph().add("WriteImages", path="out/f.####.tif")
