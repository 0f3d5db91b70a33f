"""Image augmentations for training crops (numpy / OpenCV, no torch), each a pure function of its inputs
and an explicit ``numpy.random.Generator``.

Photometric (on an s x s uint8 RGB crop): :func:`color_jitter`, :func:`gaussian_blur`,
:func:`motion_blur`, :func:`sensor_noise`; :func:`object_appearance` changes only the pixels of the
object itself (under its visible mask), not its outline or its surroundings. Geometric: :func:`inplane_rotation` returns the exact camera
roll for a rotation by ``theta`` about the optical axis (the image homography ``H = K Rz K^-1`` and the new
pose ``R' = Rz R, t' = Rz t``); the dataset warps the full image with ``H`` before cropping so every label
stays exact. Background: :func:`procedural_background` (noise / stripes / gradients / blobs) and
:func:`composite` (alpha blend with a soft mask).

Defaults live in :class:`AugmentConfig`; the dataset reads it, nothing here reads configuration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = [
    "AugmentConfig",
    "color_jitter",
    "composite",
    "gaussian_blur",
    "inplane_rotation",
    "motion_blur",
    "object_appearance",
    "procedural_background",
    "sensor_noise",
    "warp_homography",
]


@dataclass(frozen=True)
class AugmentConfig:
    """Probabilities and ranges of the training augmentations (the paper names the kinds, not the
    amounts; these follow GDR-Net / CDPN practice, made stronger in colour and blur because our
    training images are renders and the LM-O photos are soft, noisy and warm).

    ``p_background`` applies only where the instance has a ``mask_visib``. With ``background_dir`` (a
    folder of photographs, e.g. the one ``crt6d synth --backgrounds`` uses; ``crt6d train --backgrounds``)
    a share ``p_background_photo`` of the replaced backgrounds are random crops of those photos; of the
    rest, ``p_background_image`` are taken from other training images and the others are procedural.
    ``inplane_max_deg``: theta ~ U(-max, max) with probability ``p_inplane``.

    ``p_object_appearance`` (off by default; ``crt6d train --object-appearance P``): the share of crops
    whose object, under its ``mask_visib``, gets a new surface appearance (:func:`object_appearance`).
    Pasting the renders of the objects into the real photos at the true poses (docs/training.md,
    2026-12-24) showed that the rotation error on the photos comes mostly from the objects' own
    surface appearance, which vertex-coloured renders do not reproduce; this is meant to teach the
    network not to depend on it (a 600-step fine-tune with P = 0.5 did not yet, same record).
    """

    p_color: float = 0.8
    brightness: float = 0.35     # factor ~ U(1-b, 1+b)
    contrast: float = 0.35
    saturation: float = 0.4
    hue: float = 0.04            # shift in turns (1.0 = 360 deg)
    p_gaussian_blur: float = 0.3
    blur_sigma: tuple[float, float] = (0.3, 1.6)
    p_motion_blur: float = 0.15
    motion_length: tuple[int, int] = (3, 9)
    p_noise: float = 0.5
    noise_sigma: tuple[float, float] = (2.0, 10.0)  # grey levels of 255
    p_inplane: float = 0.5
    inplane_max_deg: float = 45.0
    p_background: float = 0.3
    p_background_image: float = 0.5
    background_dir: str | None = None
    p_background_photo: float = 0.5
    p_object_appearance: float = 0.0

    def __post_init__(self) -> None:
        for name in ("p_color", "p_gaussian_blur", "p_motion_blur", "p_noise", "p_inplane",
                     "p_background", "p_background_image", "p_background_photo", "p_object_appearance"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"AugmentConfig.{name} must be in [0, 1], got {v}")


# ----------------------------------------------------------------------------------------- photometric
def color_jitter(img: np.ndarray, rng: np.random.Generator, brightness: float, contrast: float,
                 saturation: float, hue: float) -> np.ndarray:
    """Brightness, contrast, saturation (multiplicative, torchvision semantics) and hue (HSV shift),
    applied in a random order. img HxWx3 uint8 RGB -> same shape/dtype."""
    x = img.astype(np.float32)
    ops = rng.permutation(4)
    for op in ops:
        if op == 0 and brightness > 0:
            x = x * rng.uniform(1 - brightness, 1 + brightness)
        elif op == 1 and contrast > 0:
            mean = (x @ np.array([0.299, 0.587, 0.114], np.float32)).mean()
            x = (x - mean) * rng.uniform(1 - contrast, 1 + contrast) + mean
        elif op == 2 and saturation > 0:
            grey = (x @ np.array([0.299, 0.587, 0.114], np.float32))[..., None]
            x = (x - grey) * rng.uniform(1 - saturation, 1 + saturation) + grey
        elif op == 3 and hue > 0:
            hsv = cv2.cvtColor((np.clip(x, 0, 255) + 0.5).astype(np.uint8), cv2.COLOR_RGB2HSV_FULL)
            shift = int(round(rng.uniform(-hue, hue) * 256)) % 256
            hsv[..., 0] = (hsv[..., 0].astype(np.int32) + shift).astype(np.uint8)  # wraps mod 256
            x = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB_FULL).astype(np.float32)
        x = np.clip(x, 0, 255)
    return (x + 0.5).astype(np.uint8)  # round


def object_appearance(img: np.ndarray, alpha: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A new surface appearance for the object under ``alpha`` (HxW uint8, 255 = object), its outline and
    everything outside it unchanged. Applied inside the mask, each drawn from ``rng``: a per-channel gain
    and a tone curve (x ** gamma), a smooth multiplicative shading field (a few cells across the crop),
    fine multiplicative texture and, half the time, one to three specular highlights. img HxWx3 uint8
    RGB -> same shape/dtype."""
    h, w = img.shape[:2]
    a = alpha.astype(np.float32)[..., None] / 255.0
    x = img.astype(np.float32) / 255.0
    gain = rng.uniform(0.6, 1.4) * rng.uniform(0.8, 1.2, 3)
    y = np.power(np.clip(x, 0.0, 1.0), rng.uniform(0.7, 1.5)) * gain.astype(np.float32)
    cells = int(rng.integers(2, 7))
    field = cv2.resize(rng.normal(0.0, 1.0, (cells, cells)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    y *= np.exp(rng.uniform(0.0, 0.4) * field)[..., None]
    fine = cv2.GaussianBlur(rng.normal(0.0, 1.0, (h, w)).astype(np.float32), (0, 0), rng.uniform(0.5, 2.0))
    y *= (1.0 + rng.uniform(0.0, 0.25) * fine / max(float(fine.std()), 1e-6))[..., None]
    if rng.random() < 0.5:
        ys, xs = np.nonzero(alpha > 127)
        for _ in range(int(rng.integers(1, 4)) if len(ys) else 0):
            j = int(rng.integers(len(ys)))
            r = rng.uniform(1.5, max(2.0, 0.08 * max(h, w)))
            yy, xx = np.ogrid[:h, :w]
            blob = np.exp(-((yy - ys[j]) ** 2 + (xx - xs[j]) ** 2) / (2.0 * r * r)).astype(np.float32)
            y += rng.uniform(0.3, 0.9) * blob[..., None]
    out = x * (1.0 - a) + np.clip(y, 0.0, 1.0) * a
    return (out * 255.0 + 0.5).astype(np.uint8)


def gaussian_blur(img: np.ndarray, sigma: float) -> np.ndarray:
    return cv2.GaussianBlur(img, (0, 0), sigmaX=float(sigma), sigmaY=float(sigma), borderType=cv2.BORDER_REFLECT)


def motion_blur(img: np.ndarray, length: int, angle_rad: float) -> np.ndarray:
    """Linear motion blur: a normalised line kernel of ``length`` px at ``angle_rad``."""
    length = max(int(length), 1)
    k = np.zeros((length, length), np.float32)
    c = (length - 1) / 2
    dx, dy = math.cos(angle_rad), math.sin(angle_rad)
    for i in np.linspace(-c, c, 2 * length):
        k[int(round(c + i * dy)), int(round(c + i * dx))] = 1.0
    return cv2.filter2D(img, -1, k / k.sum(), borderType=cv2.BORDER_REFLECT)


def sensor_noise(img: np.ndarray, rng: np.random.Generator, sigma: float) -> np.ndarray:
    """Additive Gaussian noise, per pixel and channel (``sigma``), plus a per-pixel luminance component
    (``sigma / 2``). Drawn with ``cv2.randn`` (6x faster than numpy here), its generator seeded from
    ``rng`` on every call, so the result is still a function of ``rng`` alone."""
    h, w = img.shape[:2]
    cv2.setRNGSeed(int(rng.integers(1 << 31)))
    n = np.empty((h, w * 3), np.float32)  # one channel: cv2.randn's scalar sigma covers every value
    cv2.randn(n, 0.0, float(sigma))
    lum = np.empty((h, w), np.float32)
    cv2.randn(lum, 0.0, 0.5 * float(sigma))
    n = n.reshape(h, w, 3)
    n += lum[..., None]
    n += img
    n += 0.5  # round, not truncate, on the cast below
    return np.clip(n, 0, 255, out=n).astype(np.uint8)


# ----------------------------------------------------------------------------------------- geometric
def inplane_rotation(K: np.ndarray, theta: float) -> tuple[np.ndarray, np.ndarray]:
    """Camera roll by ``theta`` (rad) about the optical axis.

    Returns ``(Rz [3,3], H [3,3])`` with ``R' = Rz @ R``, ``t' = Rz @ t`` the new pose and ``H = K Rz K^-1``
    the exact pixel map (homogeneous, pixel centres at integers) of the old image onto the new one. For
    fx == fy this is a plain rotation by theta about the principal point (clockwise on screen for theta > 0,
    since y points down)."""
    c, s = math.cos(theta), math.sin(theta)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    K = np.asarray(K, dtype=np.float64)
    return Rz, K @ Rz @ np.linalg.inv(K)


def warp_homography(img: np.ndarray, H: np.ndarray, interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
    """Warp ``img`` by the pixel map ``H`` (source -> destination), same size, black border.

    cv2 uses pixel centres at integers, which is our convention, so no half-pixel correction is needed."""
    h, w = img.shape[:2]
    return cv2.warpPerspective(img, H, (w, h), flags=interpolation, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


# ----------------------------------------------------------------------------------------- background
def procedural_background(rng: np.random.Generator, s: int) -> np.ndarray:
    """s x s x 3 uint8: one of smooth noise, stripes, a linear gradient or random blobs, random colours."""
    kind = int(rng.integers(4))
    c0, c1 = rng.uniform(0, 255, 3), rng.uniform(0, 255, 3)
    yy, xx = np.mgrid[0:s, 0:s].astype(np.float32) / s
    if kind == 0:  # multi-octave value noise
        acc = np.zeros((s, s), np.float32)
        for octave in range(1, 5):
            n = 2 ** octave + 1
            grid = rng.random((n, n)).astype(np.float32)
            acc += cv2.resize(grid, (s, s), interpolation=cv2.INTER_CUBIC) / octave
        a = (acc - acc.min()) / max(float(np.ptp(acc)), 1e-6)
    elif kind == 1:  # stripes / checks
        ang = rng.uniform(0, math.pi)
        freq = rng.uniform(2, 20)
        u = xx * math.cos(ang) + yy * math.sin(ang)
        a = (np.sin(2 * math.pi * freq * u) > 0).astype(np.float32)
        if rng.random() < 0.5:
            v = -xx * math.sin(ang) + yy * math.cos(ang)
            a = np.abs(a - (np.sin(2 * math.pi * freq * v) > 0).astype(np.float32))
    elif kind == 2:  # gradient
        ang = rng.uniform(0, 2 * math.pi)
        a = xx * math.cos(ang) + yy * math.sin(ang)
        a = (a - a.min()) / max(float(np.ptp(a)), 1e-6)
    else:  # blobs
        img = np.empty((s, s, 3), np.float32)
        img[:] = c0
        for _ in range(int(rng.integers(3, 12))):
            centre = (int(rng.integers(0, s)), int(rng.integers(0, s)))
            axes = (int(rng.integers(s // 16 + 1, s // 3 + 2)), int(rng.integers(s // 16 + 1, s // 3 + 2)))
            cv2.ellipse(img, centre, axes, float(rng.uniform(0, 180)), 0, 360, rng.uniform(0, 255, 3).tolist(), -1)
        return img.astype(np.uint8)
    out = c0[None, None, :] * (1 - a[..., None]) + c1[None, None, :] * a[..., None]
    return np.clip(out, 0, 255).astype(np.uint8)


def composite(fg: np.ndarray, bg: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """``fg * alpha + bg * (1 - alpha)``; alpha HxW float in [0, 1] (or uint8 0..255)."""
    a = alpha.astype(np.float32)
    if alpha.dtype == np.uint8:
        a = a / 255.0
    a = a[..., None]
    return np.clip(fg.astype(np.float32) * a + bg.astype(np.float32) * (1 - a) + 0.5, 0, 255).astype(np.uint8)
