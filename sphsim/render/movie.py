"""``sphsim movie``: render the frames that are missing, then encode an H.264 MP4.

Encoding uses imageio with the ffmpeg binary shipped by imageio-ffmpeg: codec libx264,
pixel format yuv420p (plays everywhere), frames padded with black to even dimensions (and to
the largest frame, should sizes differ) since yuv420p needs even width and height.
"""
from __future__ import annotations

import math
import os
from typing import Optional

import numpy as np

from sphsim.render.frames import RenderOptions, render


def check_fps(fps: float) -> None:
    if not (math.isfinite(fps) and 0.1 <= fps <= 240):
        raise ValueError(f"--fps {fps} is not valid: give a frame rate between 0.1 and 240 frames per second")


def _even_rgb(img: np.ndarray, shape) -> np.ndarray:
    if img.ndim == 2:
        img = np.stack([img] * 3, axis=-1)
    img = img[..., :3]
    if img.dtype != np.uint8:
        img = np.clip(img * (255 if img.max() <= 1.0 else 1), 0, 255).astype(np.uint8)
    H, W = shape
    out = np.zeros((H, W, 3), dtype=np.uint8)
    out[: img.shape[0], : img.shape[1]] = img[:H, :W]
    return out


def encode(frames: list[str], out: str, fps: float = 12.0) -> str:
    """Encode PNG ``frames`` (in order) into the MP4 ``out``; returns ``out``."""
    import imageio.v2 as iio
    if not frames:
        raise ValueError("no frames to encode")
    check_fps(fps)
    shapes = [iio.imread(f).shape[:2] for f in (frames[0], frames[-1])]
    H = max(s[0] for s in shapes)
    W = max(s[1] for s in shapes)
    H += H % 2
    W += W % 2
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    tmp = out + ".tmp.mp4"
    writer = iio.get_writer(tmp, format="FFMPEG", mode="I", fps=fps, codec="libx264", pixelformat="yuv420p",
                            macro_block_size=1, quality=8, ffmpeg_log_level="error")
    try:
        for f in frames:
            writer.append_data(_even_rgb(iio.imread(f), (H, W)))
    finally:
        writer.close()
    os.replace(tmp, out)
    return out


def make_movie(path: str, out: Optional[str] = None, fps: float = 12.0, opts: Optional[RenderOptions] = None,
               frames_dir: Optional[str] = None, progress: bool = True, note=None) -> str:
    """Render missing frames of run ``path`` into ``frames_dir`` (default DIR/frames), then
    encode them into ``out`` (default DIR/movie.mp4).  Frames already there are kept only if
    they were rendered with the same options (``frames.render``); the new ones get their
    colour limits, so the movie has one colour scale."""
    opts = opts or RenderOptions()
    check_fps(fps)
    if os.path.isfile(path):
        # (one snapshot made a one-frame movie, written into snapshots/)
        run = os.path.dirname(os.path.dirname(os.path.abspath(path)))
        raise ValueError(f"'{path}' is a file: sphsim movie takes a run directory (its snapshots/ make the "
                         f"frames), e.g. sphsim movie {run}; for one frame use sphsim render {path}")
    if out is None:
        base = path if os.path.isdir(path) else os.path.dirname(os.path.abspath(path))
        out = os.path.join(base, "movie.mp4")
    if os.path.isdir(path) or os.path.isfile(path):
        # a bad --out fails before any frame is rendered
        os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
        if os.path.isdir(out):
            raise ValueError(f"--out '{out}' is a directory: give the MP4 file's path, e.g. {out}/movie.mp4")
    if not out.lower().endswith(".mp4"):
        raise ValueError(f"--out '{out}': sphsim movie writes H.264 MP4 files; give a name ending in .mp4")
    frames = render(path, frames_dir, opts, missing_only=True, progress=progress, note=note)
    return encode(frames, out, fps)
