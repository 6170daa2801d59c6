"""EXR sequences: patterns, reading (types, windows, damaged files), writing, previews."""

from __future__ import annotations

import errno
import json
import os
from pathlib import Path

import numpy as np
import OpenEXR
import OpenImageIO as oiio
import pytest

from nodegraph.errors import ImageIOError
from nodegraph.graph.types import PIXEL_TYPES, Image
from nodegraph.graph import atomic
from nodegraph.io import exr

# copies of files from the openexr-images collection, with its licence (README.md there)
SAMPLES = Path(__file__).resolve().parents[1] / "data" / "exr"
SAMPLE_FILES = sorted(SAMPLES.glob("*/*.exr")) if SAMPLES.is_dir() else []
needs_samples = pytest.mark.skipif(
    not SAMPLE_FILES, reason=f"sample EXR folder {SAMPLES} is absent")


@pytest.fixture(params=["openexr-decode", "oiio-decode"])
def decoder(request, monkeypatch):
    """Run a test with the OpenEXR-bindings decoder and again with the OpenImageIO
    fallback alone."""
    if request.param == "oiio-decode":
        monkeypatch.setattr(exr, "_decode_with_openexr", lambda *a, **k: None)
    return request.param


def _rng():
    return np.random.default_rng(7)


def _multichannel(h=6, w=8, with_uint=True):
    rng = _rng()
    px = {c: rng.normal(0.5, 0.4, (h, w)).astype(np.float16) for c in "RGBA"}
    px["Z"] = rng.random((h, w)).astype(np.float32) * 1000
    if with_uint:
        # ids above 2**24 would not survive a float32 round trip
        px["id"] = rng.integers(2**24, 2**32 - 1, (h, w), dtype=np.uint32)
    return px


META = {"framesPerSecond": [24000, 1001], "PixelAspectRatio": 2.0,
        "timeCode": "10:20:30:12", "comments:shot": "sq010_sh020", "take": 3,
        "exposure": 0.25, "focus": [1.5, 2.5], "ids": [3, 4],
        "worldToCamera": [float(i) for i in range(16)]}


# ------------------------------------------------------------------------ patterns

@pytest.mark.parametrize("pattern, frame, path", [
    ("a/b.####.exr", 12, "a/b.0012.exr"),
    ("b.%04d.exr", 1001, "b.1001.exr"),
    ("b.%d.exr", 7, "b.7.exr"),
    ("b.##.exr", 12345, "b.12345.exr"),
    ("b.@@@.exr", 5, "b.005.exr"),
    ("b.####.exr", -3, "b.-003.exr"),
    ("dir.1/plate_####_v2.exr", 1, "dir.1/plate_0001_v2.exr"),
])
def test_frame_path(pattern, frame, path):
    assert exr.frame_path(pattern, frame) == path


def test_pattern_without_token_is_refused():
    with pytest.raises(ValueError, match="frame number token"):
        exr.parse_pattern("plate.exr")
    assert not exr.has_frame_token("shot#1/plate.exr")   # token only in the file name


def test_find_frames_lists_exact_padding_and_ignores_temporaries(tmp_path):
    for name in ["s.0001.exr", "s.0002.exr", "s.0010.exr", "s.1.exr", "s.00003.exr",
                 ".s.0004.exr.ab12.tmp", ".s.0007.exr", "s.0005.exr.bak", "t.0006.exr"]:
        (tmp_path / name).write_bytes(b"")
    assert exr.find_frames(str(tmp_path / "s.####.exr")) == [1, 2, 10]
    assert exr.find_frames(str(tmp_path / "s.%d.exr")) == [1]
    assert exr.find_frames(str(tmp_path / "missing" / "s.####.exr")) == []


def test_timecode_round_trip():
    for tc in ("00:00:00:00", "10:20:30:12", "23:59:59:29", "01:02:03;04"):
        assert exr.timecode_to_string(exr.timecode_from_string(tc)) == tc
    with pytest.raises(ValueError):
        exr.timecode_from_string("1:2:3")


# ------------------------------------------------------------------------ round trips

@pytest.mark.parametrize("with_uint", [False, True], ids=["oiio-writer", "openexr-writer"])
def test_write_read_round_trip_keeps_types_windows_and_header(tmp_path, with_uint, decoder):
    px = _multichannel(with_uint=with_uint)
    path = str(tmp_path / "f.exr")
    exr.write_exr(path, Image(px, META), display_window=(-3, 5, 8, 6),
                  compression="piz", hash="abc123")
    img = exr.read_exr(path)
    assert set(img.channels) == set(px)
    for name, a in px.items():
        assert img.pixels[name].dtype == a.dtype, name
        assert np.array_equal(img.pixels[name].view(np.uint8), a.view(np.uint8)), name
    h = exr.read_exr_header(path)
    assert h.display_window == h.data_window == (-3, 5, 8, 6)
    m = img.metadata
    for k, v in META.items():
        assert m[k] == v, k
    assert m["compression"] == "piz"
    assert m["nodegraph:hash"] == "abc123" == exr.read_output_hash(path)
    assert m["displayWindow"] == [-3, 5, 8, 6]
    json.dumps(m)  # JSON-able


@pytest.mark.parametrize("compression", exr.COMPRESSIONS)
def test_every_compression_writes_readable_files(tmp_path, compression):
    px = _multichannel(16, 24, with_uint=False)
    path = str(tmp_path / "c.exr")
    exr.write_exr(path, Image(px), compression=compression)
    img = exr.read_exr(path)
    assert img.metadata["compression"].split(":")[0] == compression
    if compression in ("none", "rle", "zips", "zip", "piz"):   # the lossless ones
        for name in px:
            assert np.array_equal(img.pixels[name], px[name])


def test_stale_source_hash_is_not_carried(tmp_path):
    path = str(tmp_path / "f.exr")
    exr.write_exr(path, Image(_multichannel(with_uint=False), {"nodegraph:hash": "old"}))
    assert exr.read_output_hash(path) is None


def test_other_dtypes_are_mapped_and_forced_types_applied(tmp_path):
    path = str(tmp_path / "f.exr")
    img = Image({"R": np.full((2, 3), 0.1, np.float64), "mask": np.ones((2, 3), np.uint8)})
    exr.write_exr(path, img, channel_types={"R": "half"})
    back = exr.read_exr(path)
    assert back.pixels["R"].dtype == np.float16 and back.pixels["mask"].dtype == np.uint32


@pytest.mark.parametrize("bad", [np.nan, np.inf, -1.0, 2.0**33])
def test_ids_that_uint_cannot_hold_are_refused(tmp_path, bad):
    # NaN or infinity used to be cast silently to an arbitrary id
    ids = np.full((2, 3), 7.0)
    ids[1, 2] = bad
    path = tmp_path / "ids.exr"
    with pytest.raises(ImageIOError, match=r"ids\.exr \(frame 1001\): channel 'id'.*uint"):
        exr.write_exr(str(path), Image({"id": ids}), channel_types={"id": "uint"},
                      frame=1001)
    assert not path.exists()


def test_zero_frame_rate_denominator_is_bad_metadata(tmp_path):
    img = Image({"R": np.zeros((2, 3), np.float32)})
    with pytest.raises(ImageIOError, match="bad metadata: framesPerSecond.*zero"):
        exr.write_exr(str(tmp_path / "f.exr"), img, metadata={"framesPerSecond": [24, 0]})
    with pytest.raises(ImageIOError, match="bad metadata"):
        exr.write_exr(str(tmp_path / "f.exr"), img, metadata={"framesPerSecond": "24/0"})


def _write_with_windows(path, data, display, channels):
    """An EXR with its own data and display windows, via the OpenEXR bindings."""
    def box(x, y, w, h):
        return (np.array([x, y], np.int32), np.array([x + w - 1, y + h - 1], np.int32))
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage,
              "dataWindow": box(*data), "displayWindow": box(*display)}
    OpenEXR.File(header, channels).write(path)


def test_data_window_inside_display_window_is_padded_with_zero(tmp_path, decoder):
    path = str(tmp_path / "dw.exr")
    R = np.arange(12, dtype=np.float16).reshape(3, 4) + 1
    ids = np.arange(12, dtype=np.uint32).reshape(3, 4) + 4_000_000_000
    _write_with_windows(path, (2, 1, 4, 3), (0, 0, 10, 6), {"R": R, "id": ids})
    img = exr.read_exr(path)
    assert img.shape == (6, 10)
    assert np.array_equal(img.pixels["R"][1:4, 2:6], R)
    assert np.array_equal(img.pixels["id"][1:4, 2:6], ids)
    outside = np.ones((6, 10), bool)
    outside[1:4, 2:6] = False
    assert not img.pixels["R"][outside].any() and not img.pixels["id"][outside].any()


def test_data_outside_display_window_is_cropped(tmp_path, decoder):
    path = str(tmp_path / "crop.exr")
    Z = np.arange(40, dtype=np.float32).reshape(5, 8)
    _write_with_windows(path, (-2, -1, 8, 5), (0, 0, 4, 3), {"Z": Z})
    img = exr.read_exr(path)
    assert np.array_equal(img.pixels["Z"], Z[1:4, 2:6])


def test_the_fast_decoder_is_the_one_used(tmp_path, monkeypatch):
    path = str(tmp_path / "f.exr")
    px = _multichannel()
    exr.write_exr(path, Image(px))

    def no_fallback(*a, **k):
        raise AssertionError("fell back to the OpenImageIO decoder")
    monkeypatch.setattr(exr, "_decode_with_oiio", no_fallback)
    assert np.array_equal(exr.read_exr(path).pixels["id"], px["id"])


# ------------------------------------------------------------------------ bad input

def test_missing_frame_names_path_and_frame(tmp_path):
    path = str(tmp_path / "none.1001.exr")
    with pytest.raises(ImageIOError, match=r"none\.1001\.exr \(frame 1001\).*missing"):
        exr.read_exr(path, 1001)


def test_png_renamed_exr_is_refused(tmp_path):
    png = str(tmp_path / "x.png")
    exr.write_preview(png, Image({"R": np.zeros((4, 4), np.float32)}))
    fake = tmp_path / "fake.0007.exr"
    fake.write_bytes(Path(png).read_bytes())
    with pytest.raises(ImageIOError, match=r"fake\.0007\.exr \(frame 7\): not an OpenEXR"):
        exr.read_exr(str(fake), 7)


@pytest.mark.parametrize("with_uint", [False, True])
def test_truncated_file_is_refused(tmp_path, with_uint, decoder):
    path = tmp_path / "t.0003.exr"
    exr.write_exr(str(path), Image(_multichannel(64, 64, with_uint)), compression="none")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(ImageIOError, match=r"t\.0003\.exr \(frame 3\)"):
        exr.read_exr(str(path), 3)


def test_garbage_file_is_refused(tmp_path):
    path = tmp_path / "g.exr"
    path.write_bytes(b"v/1\x01" + bytes(range(256)) * 4)
    with pytest.raises(ImageIOError, match="g.exr"):
        exr.read_exr(str(path))
    assert exr.read_output_hash(str(path)) is None


@needs_samples
@pytest.mark.parametrize("path", SAMPLE_FILES, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_sample_files_are_read_or_refused_clearly(path, decoder):
    if path.parent.name == "Damaged":
        with pytest.raises(ImageIOError) as e:
            exr.read_exr(str(path), 42)
        assert str(path) in str(e.value) and "(frame 42)" in str(e.value)
        return
    img = exr.read_exr(str(path))
    h = exr.read_exr_header(str(path))
    x, y, w, hh = h.display_window
    assert img.shape == (hh, w)
    for name, t in h.channels:
        assert img.pixels[name].dtype == np.dtype(PIXEL_TYPES[t])
    json.dumps(img.metadata)
    assert "PixelAspectRatio" in img.metadata


@needs_samples
def test_samples_match_openimageio_in_the_display_window(decoder):
    # OIIO's ImageBuf over the full (display) ROI pads with 0 and crops, as we must:
    # DisplayWindow/t07 pads every side, t03 crops, t09-t12 share no pixel at all
    for sample in SAMPLE_FILES:
        if sample.parent.name == "Damaged":
            continue
        path, name = str(sample), sample.name
        img = exr.read_exr(path)
        buf = oiio.ImageBuf(path)
        spec = buf.spec()
        full = oiio.ROI(spec.full_x, spec.full_x + spec.full_width, spec.full_y,
                        spec.full_y + spec.full_height, 0, 1, 0, spec.nchannels)
        want = buf.get_pixels(oiio.HALF, full)
        got = np.stack([img.pixels[c] for c in spec.channelnames], -1)
        assert np.array_equal(got, want), name


@needs_samples
def test_sample_tiled_mipmapped_and_luminance_files_read_top_level(decoder):
    mip = exr.read_exr(str(SAMPLES / "MultiResolution" / "ColorCodedLevels.exr"))
    assert mip.shape == (512, 512) and mip.channels == ["R", "G", "B", "A"]
    lum = exr.read_exr(str(SAMPLES / "LuminanceChroma" / "Garden.exr"))
    assert lum.channels == ["Y"] and lum.shape == (493, 874)
    assert lum.pixels["Y"].dtype == np.float16
    t15 = exr.read_exr(str(SAMPLES / "DisplayWindow" / "t15.exr"))
    assert t15.metadata["PixelAspectRatio"] == 1.5


# ------------------------------------------------------------------------ atomicity

def _no_temporaries(folder) -> bool:
    return not [p for p in os.listdir(folder) if p.startswith(".")]


@pytest.mark.parametrize("with_uint", [False, True])
def test_failure_mid_write_leaves_no_frame_and_no_temporary(tmp_path, monkeypatch,
                                                            with_uint):
    final = tmp_path / "out.1001.exr"
    name = "_write_with_openexr" if with_uint else "_write_with_oiio"
    real = getattr(exr, name)

    def half_then_fail(tmp, *a, **kw):
        real(tmp, *a, **kw)                          # a complete file...
        with open(tmp, "r+b") as f:                  # ...cut short, as by a crash
            f.truncate(os.path.getsize(tmp) // 2)
        raise RuntimeError("simulated crash mid-write")

    monkeypatch.setattr(exr, name, half_then_fail)
    with pytest.raises(RuntimeError, match="simulated"):
        exr.write_exr(str(final), Image(_multichannel(with_uint=with_uint)), frame=1001)
    assert not final.exists()
    assert _no_temporaries(tmp_path)


def test_failed_overwrite_keeps_the_old_frame(tmp_path, monkeypatch):
    final = tmp_path / "out.exr"
    exr.write_exr(str(final), Image(_multichannel(with_uint=False)), hash="old")
    before = final.read_bytes()

    def fail(tmp, *a, **kw):
        Path(tmp).write_bytes(b"partial")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(exr, "_write_with_oiio", fail)
    with pytest.raises(ImageIOError, match=r"out\.exr \(frame 5\).*disk full"):
        exr.write_exr(str(final), Image(_multichannel(with_uint=False)), frame=5)
    assert final.read_bytes() == before
    assert _no_temporaries(tmp_path)


def test_unwritable_folder_names_the_path(tmp_path, monkeypatch):
    # running as root, a chmod'ed folder stays writable: simulate the refusal
    def refuse(path, *a, **kw):
        raise PermissionError(errno.EACCES, "Permission denied", path)
    monkeypatch.setattr(atomic.os, "makedirs", refuse)
    target = tmp_path / "ro" / "f.0001.exr"
    with pytest.raises(ImageIOError, match=r"f\.0001\.exr \(frame 1\).*permission"):
        exr.write_exr(str(target), Image(_multichannel(with_uint=False)), frame=1)


def test_folder_that_is_a_file_names_the_path(tmp_path):
    blocker = tmp_path / "blocker"
    blocker.write_text("not a folder")
    with pytest.raises(ImageIOError, match="blocker"):
        exr.write_exr(str(blocker / "f.exr"), Image(_multichannel(with_uint=False)))


def test_temp_file_is_hidden_and_beside_the_target(tmp_path):
    tmp = atomic.temp_path_for(str(tmp_path / "a.0001.exr"))
    assert os.path.dirname(tmp) == str(tmp_path)
    assert os.path.basename(tmp).startswith(".a.0001.exr.")


# ------------------------------------------------------------------------ previews

def _read_u8(path):
    inp = oiio.ImageInput.open(path)
    arr = inp.read_image(oiio.UINT8)
    n = inp.spec().nchannels
    inp.close()
    return arr, n


def test_preview_goes_through_the_srgb_transfer_not_a_clip(tmp_path):
    grey = np.full((4, 4), 0.18, np.float16)
    img = Image({"R": grey, "G": grey, "B": grey, "A": np.ones((4, 4), np.float16)})
    png = str(tmp_path / "p.png")
    exr.write_image(png, img)
    arr, n = _read_u8(png)
    assert n == 4                         # alpha kept
    assert abs(int(arr[0, 0, 0]) - 118) <= 1   # sRGB(0.18) = 0.461; a raw clip gives 46
    assert arr[0, 0, 3] == 255
    jpg = str(tmp_path / "p.jpg")
    exr.write_image(jpg, img)
    arr, n = _read_u8(jpg)
    assert n == 3 and abs(int(arr[0, 0, 0]) - 118) <= 2


def test_preview_of_luminance_image_is_grey(tmp_path):
    png = str(tmp_path / "y.png")
    exr.write_preview(png, Image({"Y": np.full((2, 2), 1.0, np.float32)}))
    arr, n = _read_u8(png)
    assert n == 3 and (arr == 255).all()


def test_unknown_extension_is_refused(tmp_path):
    with pytest.raises(ImageIOError, match="tif"):
        exr.write_image(str(tmp_path / "x.tif"), Image({"R": np.zeros((2, 2), np.float32)}))
