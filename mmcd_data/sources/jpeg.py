"""The JPEG encoder every source adapter uses for images it has to re-encode (raw ROS 2 images,
a non-JPEG CompressedImage, COOPERNAUT's PNGs): one quality, one encoder, below the adapters so
none imports another (docs/architecture.md §2)."""

from __future__ import annotations

import cv2
import numpy as np

JPEG_QUALITY = 95


def encode_jpeg(bgr: np.ndarray) -> bytes:
    """An 8-bit BGR image → JPEG bytes at JPEG_QUALITY; ValueError if OpenCV cannot encode it."""
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()
