"""Square crops of full images (numpy / OpenCV), matching :mod:`crt6d.model.geometry` exactly.

A crop box is (cx, cy, side) in full-image pixels with pixel centres at integers; crop pixel u' maps to
image pixel u by ``u' = (u + 0.5 - (cx - side/2)) * s/side - 0.5``. The crop is one affine warp
(bilinear, constant 0 border), so no half-pixel drift between the pixels and the crop intrinsics.
"""

from __future__ import annotations

import cv2
import numpy as np


def crop_affine(box: tuple[float, float, float] | np.ndarray, s: int) -> np.ndarray:
    """2x3 matrix mapping full-image pixels to crop pixels."""
    cx, cy, side = (float(v) for v in box)
    a = s / side
    return np.array([[a, 0.0, (0.5 - cx + side / 2) * a - 0.5],
                     [0.0, a, (0.5 - cy + side / 2) * a - 0.5]], dtype=np.float64)


def crop_image(image: np.ndarray, box, s: int, interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
    """image HxW[xC] -> s x s[xC] crop of ``box`` (cx, cy, side); outside the image is 0.

    When the crop shrinks the image a lot, the image is area-downsampled first (anti-aliasing) with the
    affine adjusted, so the geometry stays exact.
    """
    M = crop_affine(box, s)
    a = M[0, 0]
    if a < 0.5 and interpolation == cv2.INTER_LINEAR:
        f = int(np.floor(1.0 / a))  # integer pre-shrink factor >= 2
        h, w = image.shape[:2]
        small = cv2.resize(image, (max(1, w // f), max(1, h // f)), interpolation=cv2.INTER_AREA)
        # pixel centres: u_small = (u + 0.5)/f - 0.5 (x scale exactly f because of floor division
        # we use the real ratio per axis)
        sx = small.shape[1] / w
        sy = small.shape[0] / h
        # u = (u_small + 0.5)/sx - 0.5
        P = np.array([[1 / sx, 0, 0.5 / sx - 0.5], [0, 1 / sy, 0.5 / sy - 0.5], [0, 0, 1]])
        M = (np.vstack([M, [0, 0, 1]]) @ P)[:2]
        image = small
    return cv2.warpAffine(image, M, (s, s), flags=interpolation, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def crop_intrinsics_np(K: np.ndarray, box, s: int) -> np.ndarray:
    """numpy twin of geometry.crop_intrinsics: K [3,3] -> K of the s x s crop."""
    A = np.vstack([crop_affine(box, s), [0.0, 0.0, 1.0]])
    return A @ np.asarray(K, dtype=np.float64)


def square_box_np(bbox_xywh, scale: float = 1.2) -> np.ndarray:
    """(x, y, w, h) -> (cx, cy, side = scale * max(w, h))."""
    x, y, w, h = (float(v) for v in bbox_xywh)
    return np.array([x + w / 2, y + h / 2, scale * max(w, h)], dtype=np.float64)
