"""Camera response for synthetic images: exposure, white balance, vignetting, defocus / motion blur,
signal-dependent noise, tone curve, saturation, quantisation and optional JPEG artefacts.

Aimed at the look of the LM-O photos (old RGB-D sensor: soft focus, noise, limited dynamic range,
warm light). ``SensorParams.sample(rng)`` draws one parameter set; ``apply_sensor`` is a pure
function of the image and the parameters plus a noise generator, so the result is reproducible.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

__all__ = ["SensorParams", "apply_sensor"]


@dataclasses.dataclass(frozen=True)
class SensorParams:
    exposure: float = 1.0
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)
    vignetting: float = 0.0          # relative fall-off at the image corner
    blur_sigma: float = 0.0          # Gaussian defocus, px
    motion_len: int = 0              # motion blur length, px (0 = none)
    motion_angle: float = 0.0        # rad
    shot_noise: float = 0.0          # variance per unit signal
    read_noise: float = 0.0          # std
    gamma: float = 1.0               # output = input ** (1 / gamma)
    black: float = 0.0               # black level lift (limited dynamic range)
    white: float = 1.0               # white level
    saturation: float = 1.0
    jpeg_quality: int = 0            # 0 = no JPEG round trip

    @classmethod
    def sample(cls, rng: np.random.Generator) -> SensorParams:
        wb = 1.0 + rng.normal(0, 0.07, 3)
        wb = wb / wb[1]
        motion = rng.random() < 0.15
        return cls(
            exposure=float(np.exp(rng.uniform(np.log(0.65), np.log(1.5)))),
            white_balance=tuple(float(x) for x in wb),
            vignetting=float(rng.uniform(0.0, 0.45)),
            blur_sigma=float(rng.uniform(0.0, 1.6)) if rng.random() < 0.85 else 0.0,
            motion_len=int(rng.integers(3, 10)) if motion else 0,
            motion_angle=float(rng.uniform(0, np.pi)),
            shot_noise=float(rng.uniform(0.0, 0.006)),
            read_noise=float(rng.uniform(0.002, 0.025)),
            gamma=float(rng.uniform(0.8, 1.3)),
            black=float(rng.uniform(0.0, 0.08)),
            white=float(rng.uniform(0.85, 1.0)),
            saturation=float(rng.uniform(0.65, 1.2)),
            jpeg_quality=int(rng.integers(55, 96)) if rng.random() < 0.5 else 0,
        )


def _motion_kernel(length: int, angle: float) -> np.ndarray:
    k = np.zeros((length, length), np.float32)
    c = (length - 1) / 2
    dx, dy = np.cos(angle) * c, np.sin(angle) * c
    cv2.line(k, (int(round(c - dx)), int(round(c - dy))), (int(round(c + dx)), int(round(c + dy))), 1.0, 1)
    return k / max(float(k.sum()), 1e-6)


_VIGNETTE_CACHE: dict[tuple[int, int], np.ndarray] = {}


def _radius2(h: int, w: int) -> np.ndarray:
    """Squared normalised distance from the image centre (1 at the middle of each border, 2 at corners)."""
    r2 = _VIGNETTE_CACHE.get((h, w))
    if r2 is None:
        y, x = np.ogrid[0:h, 0:w]
        r2 = (((x - (w - 1) / 2) / (w / 2)) ** 2 + ((y - (h - 1) / 2) / (h / 2)) ** 2).astype(np.float32)
        _VIGNETTE_CACHE[(h, w)] = r2
    return r2


def apply_sensor(rgb: np.ndarray, p: SensorParams, rng: np.random.Generator) -> np.ndarray:
    """Float RGB [H,W,3] (renderer output, ~[0,1]) -> uint8 RGB [H,W,3] through the camera model."""
    h, w = rgb.shape[:2]
    img = rgb.astype(np.float32) * (np.float32(p.exposure) * np.asarray(p.white_balance, np.float32))
    if p.vignetting > 0:
        img *= (1.0 - np.float32(p.vignetting / 2.0) * _radius2(h, w))[..., None]
    if p.blur_sigma > 0.05:
        img = cv2.GaussianBlur(img, (0, 0), p.blur_sigma)
    if p.motion_len > 1:
        img = cv2.filter2D(img, -1, _motion_kernel(p.motion_len, p.motion_angle))
    np.clip(img, 0.0, 1.0, out=img)
    if p.shot_noise > 0 or p.read_noise > 0:
        std = np.sqrt(img * np.float32(p.shot_noise) + np.float32(p.read_noise ** 2))
        img += std * rng.standard_normal(img.shape, dtype=np.float32)
    if p.saturation != 1.0:
        grey = img.mean(axis=2, keepdims=True)
        img = grey + (img - grey) * np.float32(p.saturation)
    # tone curve (gamma, black/white level) and quantisation through a 12-bit look-up table
    q = np.clip(img * 4095.0 + 0.5, 0, 4095).astype(np.uint16)
    lut = p.black + (p.white - p.black) * (np.arange(4096) / 4095.0) ** (1.0 / p.gamma)
    lut = np.clip(lut * 255.0 + 0.5, 0, 255).astype(np.uint8)
    out = lut[q]
    if p.jpeg_quality:
        ok, buf = cv2.imencode(".jpg", out[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, p.jpeg_quality])
        if ok:
            out = cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1]
    return np.ascontiguousarray(out)
