"""Frames without a window: RGB arrays (``(height, width, 3)`` uint8, Gymnasium's
``rgb_array`` convention) written as PNG stills or an animated GIF."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from PIL import Image


def _image(frame: np.ndarray) -> Image.Image:
    frame = np.asarray(frame)
    if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
        raise ValueError(
            f"a frame is a (height, width, 3) uint8 array, got {frame.dtype} {frame.shape}"
        )
    return Image.fromarray(frame, mode="RGB")


def save_png(frame: np.ndarray, path: str | Path) -> Path:
    """Write one frame as a PNG; return its path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _image(frame).save(path, format="PNG")
    return path


def save_gif(frames: Sequence[np.ndarray], path: str | Path, fps: float = 30.0) -> Path:
    """Write ``frames`` as an animated GIF that loops forever; return its path."""
    if not frames:
        raise ValueError("an animation needs at least one frame")
    if not fps > 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    images = [_image(frame) for frame in frames]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    images[0].save(
        path,
        format="GIF",
        save_all=True,
        append_images=images[1:],
        duration=max(20, round(1000 / fps)),  # ms per frame; browsers clamp below 20
        loop=0,
    )
    return path
