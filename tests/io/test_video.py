"""ReadVideo and OCIOColorSpace: frame-exact lazy decoding, colour, metadata, errors.

Clips are made in the tests with PyAV (tests/io/clips.py): an H.264 clip with B-frames
and a GOP of 10 (also in Matroska), a 10-bit ProRes clip, a 10-bit H.265 clip with
B-frames, MJPEG in AVI, a 16-bit FFV1 clip tagged sRGB.
"""

from __future__ import annotations

import os
import pickle
import sys
from pathlib import Path

import numpy as np
import pytest

import nodegraph as ng
from nodegraph.errors import ImageIOError, NodegraphError
from nodegraph.io import video

sys.path.insert(0, os.path.dirname(__file__))
import clips  # noqa: E402

REAL_CLIP = Path(__file__).resolve().parents[2] / "data" / "jumping_jacks" / "jumping_jacks.mp4"
W, H = 160, 96


@pytest.fixture(scope="module")
def clipdir(tmp_path_factory):
    d = tmp_path_factory.mktemp("clips")
    clips.write_clip(d / "h264.mp4", clips.moving_pattern(60, W, H), gop=10, bframes=2)
    deep = clips.moving_pattern(24, W, H, seed=1, dtype=np.uint16)
    clips.write_clip(d / "prores.mov", deep, codec="prores_ks", pix_fmt="yuv422p10le",
                     in_format="rgb48le", metadata={"timecode": "01:00:00:00"})
    clips.write_clip(d / "mjpeg.avi", clips.moving_pattern(12, W, H, seed=2),
                     codec="mjpeg", pix_fmt="yuvj420p")
    clips.write_clip(d / "h264.mkv", clips.moving_pattern(25, W, H, seed=3), gop=8)
    clips.write_clip(d / "h265_10bit.mp4", clips.moving_pattern(24, W, H, seed=4,
                                                               dtype=np.uint16),
                     codec="libx265", pix_fmt="yuv420p10le", in_format="rgb48le",
                     options={"x265-params": "keyint=8:min-keyint=8:scenecut=0:"
                                             "bframes=2:log-level=error"})
    return d


@pytest.fixture(autouse=True)
def fresh_decoders():
    video.close_decoders()
    yield
    video.close_decoders()


def _sequential(path, **kw):
    frames = video.read_video(str(path), **kw)
    return frames, [frames.frame(n).stack(list("RGBA")) for n in frames.frame_numbers]


@pytest.mark.parametrize("name", ["h264.mp4", "prores.mov", "mjpeg.avi", "h264.mkv",
                                  "h265_10bit.mp4"])
def test_frame_read_alone_equals_sequential_decoding_bit_for_bit(clipdir, name):
    path = clipdir / name
    reference = clips.decode_all_planes(path)       # plain PyAV, first to last
    frames, seq = _sequential(path)
    assert len(frames) == len(reference)
    n_total = len(reference)
    picks = sorted({n_total - 1, n_total // 2 + 1, 1, 0, n_total // 3, 7 % n_total})
    for k in picks[::-1] + picks:                   # backwards then forwards: seeks
        video.close_decoders()
        alone = video.read_video(str(path))
        n = alone.frame_numbers[k]
        np.testing.assert_array_equal(alone.frame(n).stack(list("RGBA")), seq[k])
        dec = video.decoder_for(alone._compute.index)
        np.testing.assert_array_equal(clips.planes_of(dec.decode(k)), reference[k])


def test_the_h264_clip_has_b_frames_and_key_frames_every_10(clipdir):
    import av
    with av.open(str(clipdir / "h264.mp4")) as c:
        pkts = [p for p in c.demux(c.streams.video[0]) if p.size]
    pts = [p.pts for p in pkts]
    assert pts != sorted(pts), "no B-frames: decode order equals display order"
    ix = video.probe_video(str(clipdir / "h264.mp4"))
    step = ix.pts[1] - ix.pts[0]
    assert [k // step for k in ix.key_pts] == list(range(0, 60, 10))


def test_reading_frame_40_alone_decodes_at_most_one_gop(clipdir):
    frames = video.read_video(str(clipdir / "h264.mp4"))
    before = video.decoded_frame_count()
    frames.frame(40)
    used = video.decoded_frame_count() - before
    # frame 40 is the file's 40th (index 39); its key frame is index 30
    assert 1 <= used <= 10
    # the next frame continues from there: one more decode, no seek back
    before = video.decoded_frame_count()
    frames.frame(41)
    assert video.decoded_frame_count() - before == 1
    # a frame of an earlier GOP seeks: at most one GOP again
    before = video.decoded_frame_count()
    frames.frame(5)
    assert video.decoded_frame_count() - before <= 10


def test_frames_pickle_without_the_open_container_and_reopen_lazily(clipdir):
    frames = video.read_video(str(clipdir / "h264.mp4"))
    a = frames.frame(23).stack()
    data = pickle.dumps(frames)                     # while the decoder is open
    assert b"InputContainer" not in data
    video.close_decoders()
    b = pickle.loads(data).frame(23).stack()
    np.testing.assert_array_equal(a, b)


def test_srgb_mid_grey_reads_as_ocio_linear_0_2140(tmp_path):
    # 16-bit RGB FFV1 tagged sRGB (trc 13): 32768/65535 is 0.5 to 8e-6
    grey = [np.full((32, 48, 3), 32768, np.uint16)] * 3
    path = tmp_path / "grey.mkv"
    clips.write_clip(path, grey, codec="ffv1", pix_fmt="gbrp16le", in_format="rgb48le",
                     tags={"color_trc": 13, "color_primaries": 1})
    frames = video.read_video(str(path))
    assert frames.metadata["nodegraph:colorspace"] == "sRGB Encoded Rec.709 (sRGB)"
    img = frames.frame(2)
    for c in "RGB":
        np.testing.assert_allclose(img.pixels[c], 0.2140, atol=5e-5)
    np.testing.assert_array_equal(img.pixels["A"], 1.0)
    raw = video.read_video(str(path), colorspace="raw").frame(2)
    np.testing.assert_allclose(raw.pixels["R"], 32768 / 65535, rtol=0, atol=1e-7)


def test_untagged_video_reads_as_srgb_and_tags_choose_the_space(tmp_path, clipdir):
    assert video.read_video(str(clipdir / "h264.mp4")).metadata[
        "nodegraph:colorspace"] == "sRGB Encoded Rec.709 (sRGB)"
    assert video.colorspace_from_tags(1, 1) == "Camera Rec.709"
    assert video.colorspace_from_tags(9, 16) == "Rec.2100-PQ - Display"
    assert video.colorspace_from_tags(2, 2) == "sRGB Encoded Rec.709 (sRGB)"
    # the conversion is OCIO's: a named space gives exactly its processor's values
    raw = video.read_video(str(clipdir / "h264.mp4"), colorspace="raw").frame(3)
    g24 = video.read_video(str(clipdir / "h264.mp4"),
                           colorspace="Gamma 2.4 Encoded Rec.709").frame(3)
    rgb = raw.stack(list("RGB"))
    want = video.convert_colorspace(rgb, video.DEFAULT_CONFIG,
                                    "Gamma 2.4 Encoded Rec.709", video.SCENE_LINEAR)
    np.testing.assert_array_equal(g24.stack(list("RGB")), want)
    # a space of other primaries mixes channels: every pixel through OCIO, same result
    p3 = video.read_video(str(clipdir / "h264.mp4"), colorspace="sRGB Encoded P3-D65")
    np.testing.assert_array_equal(
        p3.frame(3).stack(list("RGB")),
        video.convert_colorspace(rgb, video.DEFAULT_CONFIG, "sRGB Encoded P3-D65",
                                 video.SCENE_LINEAR))
    # and that is a power 2.4 (no linear toe in this space), to OCIO's fast-pow accuracy
    np.testing.assert_allclose(want, rgb ** 2.4, rtol=5e-5, atol=1e-6)


def test_ten_bit_prores_keeps_more_than_256_levels(tmp_path):
    ramp = np.tile(np.linspace(0, 65535, 512).astype(np.uint16)[None, :, None], (16, 1, 3))
    path = tmp_path / "ramp.mov"
    clips.write_clip(path, [ramp] * 2, codec="prores_ks", pix_fmt="yuv422p10le",
                     in_format="rgb48le")
    raw = video.read_video(str(path), colorspace="raw").frame(1)
    levels = np.unique(raw.pixels["G"][8])
    assert len(levels) > 400               # 10 bits: ~512 distinct of 512 columns
    assert raw.pixels["G"].dtype == np.float32


def test_metadata_fps_timecode_pixel_aspect(clipdir):
    frames = video.read_video(str(clipdir / "prores.mov"), first_frame=1001)
    m = frames.metadata
    assert m["framesPerSecond"] == [24, 1]
    assert m["PixelAspectRatio"] == 1.0
    assert m["timeCode"] == "01:00:00:00"
    assert m["displayWindow"] == [0, 0, W, H]
    assert frames.frame_numbers[0] == 1001 and len(frames) == 24
    assert frames.frame(1001).metadata["timeCode"] == "01:00:00:00"
    assert frames.frame(1025 - 1).metadata["timeCode"] == "01:00:00:23"


def test_timecode_arithmetic_counts_drop_frames():
    from fractions import Fraction
    assert video.timecode_offset("00:00:59:23", 1, Fraction(24, 1)) == "00:01:00:00"
    assert video.timecode_offset("00:00:00:23", 1, Fraction(24, 1)) == "00:00:01:00"
    ntsc = Fraction(30000, 1001)
    assert video.timecode_offset("00:00:59;29", 1, ntsc) == "00:01:00;02"
    assert video.timecode_offset("00:09:59;29", 1, ntsc) == "00:10:00;00"
    assert video.timecode_offset("00:00:00;00", 17982, ntsc) == "00:10:00;00"


@pytest.mark.skipif(not REAL_CLIP.is_file(), reason="the real clip is absent")
def test_the_real_clip_reads_81_frames_960x540():
    frames = video.read_video(str(REAL_CLIP))
    assert len(frames) == 81 and frames.frame_numbers == tuple(range(1, 82))
    assert (frames.width, frames.height) == (960, 540)
    assert frames.metadata["framesPerSecond"] == [30, 1]
    assert frames.metadata["nodegraph:colorspace"] == "Camera Rec.709"   # BT.709 tags
    img = frames.frame(81)
    assert img.shape == (540, 960)
    assert set(img.pixels) == set("RGBA")
    assert 0.05 < float(np.mean(img.pixels["G"])) < 0.9


def test_read_video_node_and_ocio_node_in_a_graph(clipdir):
    g = ng.Graph()
    g.add("ReadVideo", id="plate", path=str(clipdir / "h264.mp4"), colorspace="raw")
    g.add("OCIOColorSpace", id="lin", **{"in": "srgb_tx", "out": "Linear Rec.709 (sRGB)"})
    g.connect("plate", "frames", "lin", "frames")
    raw = g.evaluate("plate", "frames").frame(12)
    lin = g.evaluate("lin", "frames").frame(12)
    direct = video.read_video(str(clipdir / "h264.mp4")).frame(12)   # tags: none -> sRGB
    np.testing.assert_array_equal(lin.stack(list("RGB")), direct.stack(list("RGB")))
    np.testing.assert_array_equal(lin.pixels["A"], raw.pixels["A"])


def test_unknown_colour_space_is_one_error_listing_close_matches(clipdir):
    g = ng.Graph()
    g.add("ReadVideo", id="plate", path=str(clipdir / "h264.mp4"), colorspace="raw")
    g.add("OCIOColorSpace", id="lin", **{"in": "sRGB Encoded Rec709", "out": "lin_rec709"})
    g.connect("plate", "frames", "lin", "frames")
    with pytest.raises(NodegraphError) as e:
        g.evaluate("lin", "frames")
    msg = str(e.value)
    assert "lin" in msg and "'sRGB Encoded Rec709'" in msg
    assert "'sRGB Encoded Rec.709 (sRGB)'" in msg and "\n" not in msg
    with pytest.raises(ImageIOError, match="colorspace 'Camera Rec709'.*'Camera Rec.709'"):
        video.read_video(str(clipdir / "h264.mp4"), colorspace="Camera Rec709")


def test_errors_name_path_and_frame(tmp_path, clipdir):
    with pytest.raises(ImageIOError, match=r"nope\.mp4: no such file"):
        video.read_video(str(tmp_path / "nope.mp4"))
    text = tmp_path / "notes.mp4"
    text.write_text("this is not a video\n" * 20)
    with pytest.raises(ImageIOError, match=r"notes\.mp4: not a readable video"):
        video.read_video(str(text))
    with pytest.raises(ImageIOError, match=r"not a video file name"):
        video.read_video(str(tmp_path / "plate.exr"))
    frames = video.read_video(str(clipdir / "h264.mp4"))
    with pytest.raises(ImageIOError, match=r"h264\.mp4 \(frame 61\): past the end of the "
                                           r"video \(frames 1-60\)"):
        frames.frame(61)
