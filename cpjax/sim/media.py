"""Pictures and videos for people: contact sheets, PNG and MP4 writers (OpenCV)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def depth_to_rgb(depth: np.ndarray, near: float = 0.3, far: float = 3.0) -> np.ndarray:
    """Colour-mapped depth (H, W) -> uint8 (H, W, 3); black where nothing was hit (0)."""
    x = np.clip((depth - near) / (far - near), 0.0, 1.0)
    img = cv2.applyColorMap((255 * (1.0 - x)).astype(np.uint8), cv2.COLORMAP_VIRIDIS)[..., ::-1]
    return np.where(depth[..., None] > 0, img, 0).astype(np.uint8)


def _label(img: np.ndarray, text: str) -> np.ndarray:
    img = np.ascontiguousarray(img)
    cv2.putText(img, text, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def contact_sheet(rgb: np.ndarray, depth: np.ndarray | None = None, names=None, scale: int = 2) -> np.ndarray:
    """Views side by side: rgb (V, H, W, 3) in the top row, depth (V, H, W) below if given."""
    v = rgb.shape[0]
    names = names or [str(i) for i in range(v)]
    up = lambda a: cv2.resize(a, (a.shape[1] * scale, a.shape[0] * scale), interpolation=cv2.INTER_NEAREST)  # noqa: E731
    top = np.concatenate([_label(up(rgb[i]), names[i]) for i in range(v)], axis=1)
    if depth is None:
        return top
    bottom = np.concatenate([_label(up(depth_to_rgb(depth[i])), names[i] + " depth") for i in range(v)], axis=1)
    return np.concatenate([top, bottom], axis=0)


def write_png(path: Path, rgb: np.ndarray) -> None:
    """Write an RGB uint8 image; OSError if OpenCV cannot."""
    if not cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1])):
        raise OSError(f"could not write {path}")


def write_mp4(path: Path, frames: np.ndarray, fps: int = 20, scale: int = 2) -> None:
    """Write RGB uint8 frames (T, H, W, 3) as an MP4 (mp4v)."""
    t, h, w, _ = frames.shape
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w * scale, h * scale))
    if not vw.isOpened():
        raise OSError(f"could not open a video writer for {path}")
    for f in frames:
        vw.write(cv2.resize(np.ascontiguousarray(f[..., ::-1]), (w * scale, h * scale), interpolation=cv2.INTER_NEAREST))
    vw.release()
