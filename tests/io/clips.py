"""Small video clips made with PyAV for the reader's tests (no files in the repo)."""

from __future__ import annotations

import numpy as np


def moving_pattern(n_frames: int, width: int, height: int, seed: int = 0,
                   dtype=np.uint8) -> list[np.ndarray]:
    """``n_frames`` RGB frames of a textured pattern moving by a few pixels per frame,
    each frame different (so a wrong frame is caught), smooth enough for a codec."""
    rng = np.random.default_rng(seed)
    big = rng.random((height // 4 + 4, width // 4 + 4 + n_frames, 3))
    big = np.kron(big, np.ones((4, 4, 1)))          # 4x4 blocks: codec-friendly
    top = np.iinfo(dtype).max
    out = []
    for k in range(n_frames):
        f = big[:height, 4 * k // 3: 4 * k // 3 + width]
        if f.shape[1] < width:
            f = np.pad(f, ((0, 0), (0, width - f.shape[1]), (0, 0)), mode="edge")
        # a frame counter in the corner: a bar whose length is the frame index
        f = f.copy()
        f[:4, :] = 0
        f[:4, :min(width, 2 * k)] = 1
        out.append(np.round(f * top).astype(dtype))
    return out


def write_clip(path, frames, codec="libx264", rate=24, pix_fmt="yuv420p",
               in_format="rgb24", gop=10, bframes=2, options=None, tags=None,
               metadata=None, container_options=None) -> None:
    """Encode RGB ``frames`` (uint8 rgb24 or uint16 rgb48le) into ``path``.

    ``tags``: codec colour tags to set, e.g. ``{"color_trc": 13}``; ``metadata``:
    stream metadata (``{"timecode": "01:00:00:00"}``).
    """
    import av
    h, w = frames[0].shape[:2]
    with av.open(str(path), "w", options=dict(container_options or {})) as c:
        s = c.add_stream(codec, rate=rate)
        s.width, s.height, s.pix_fmt = w, h, pix_fmt
        opts = dict(options or {})
        if codec == "libx264":
            opts.setdefault("x264-params", f"keyint={gop}:min-keyint={gop}:"
                            f"scenecut=0:bframes={bframes}")
            opts.setdefault("preset", "ultrafast" if bframes == 0 else "fast")
        s.options = opts
        if codec != "libx264":
            s.codec_context.gop_size = gop
        for k, v in (tags or {}).items():
            setattr(s.codec_context, k, v)
        for k, v in (metadata or {}).items():
            s.metadata[k] = v
        for f in frames:
            vf = av.VideoFrame.from_ndarray(f, format=in_format)
            for k, v in (tags or {}).items():
                try:
                    setattr(vf, k, v)
                except (AttributeError, TypeError):
                    pass
            for pkt in s.encode(vf):
                c.mux(pkt)
        for pkt in s.encode():
            c.mux(pkt)


def decode_all_planes(path) -> list[np.ndarray]:
    """Every frame of ``path`` decoded sequentially by plain PyAV, as the decoder's
    own planes (no colour conversion): the reference for frame-exact access."""
    import av
    with av.open(str(path)) as c:
        return [planes_of(f) for f in c.decode(c.streams.video[0])]


def planes_of(frame) -> np.ndarray:
    """A decoded VideoFrame's pixel bytes, plane by plane, without row padding."""
    bps = 2 if max(c.bits for c in frame.format.components) > 8 else 1
    rows = []
    for p in frame.planes:
        a = np.frombuffer(p, np.uint8).reshape(p.height, p.line_size)
        rows.append(a[:, :p.width * bps].ravel())
    return np.concatenate(rows)
