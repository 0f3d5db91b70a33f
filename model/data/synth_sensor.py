"""Camera response for synthetic images: auto exposure, white balance, vignetting, defocus / motion
blur, signal-dependent noise, saturation, tone curve (display gamma), quantisation and optional JPEG
artefacts.

The input is the renderer's linear-light RGB; the tone curve ``x ** (1 / gamma)`` with ``gamma`` drawn
around the sRGB display gamma (2.2) encodes it for 8 bits. Auto exposure scales the image so that its
centre-weighted mean luminance hits a drawn target (as a camera's metering does), then ``exposure``
jitters that. Aimed at the look of the LM-O photos (old RGB-D sensor: bright, saturated, high contrast,
some noise and soft focus, warm light); the ranges were set by comparing ``crt6d synth-stats`` of renders
against the real photos. ``SensorParams.sample(rng)`` draws one parameter set; ``apply_sensor`` is a pure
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
    gamma: float = 1.0               # output = input ** (1 / gamma); ~2.2 for linear renderer output
    auto_exposure: float = 0.0       # > 0: scale to this centre-weighted mean luminance first (linear)
    black: float = 0.0               # black level lift (limited dynamic range)
    white: float = 1.0               # white level
    saturation: float = 1.0
    contrast: float = 1.0            # display-domain contrast about mid grey (clips, as a camera's curve)
    jpeg_quality: int = 0            # 0 = no JPEG round trip

    @classmethod
    def sample(cls, rng: np.random.Generator) -> SensorParams:
        wb = 1.0 + rng.normal(0, 0.07, 3)
        wb = wb / wb[1]
        motion = rng.random() < 0.15
        return cls(
            exposure=float(np.exp(rng.uniform(np.log(0.8), np.log(1.25)))),
            white_balance=tuple(float(x) for x in wb),
            vignetting=float(rng.uniform(0.0, 0.3)),
            blur_sigma=float(rng.uniform(0.0, 1.1)) if rng.random() < 0.7 else 0.0,
            motion_len=int(rng.integers(3, 8)) if motion else 0,
            motion_angle=float(rng.uniform(0, np.pi)),
            shot_noise=float(rng.uniform(0.0, 0.004)),
            read_noise=float(rng.uniform(0.001, 0.012)),
            gamma=float(rng.uniform(1.9, 2.6)),
            black=float(rng.uniform(0.01, 0.06)),
            white=float(rng.uniform(0.88, 1.0)),
            saturation=float(rng.uniform(0.65, 1.25)),
            jpeg_quality=int(rng.integers(60, 96)) if rng.random() < 0.5 else 0,
            auto_exposure=float(rng.uniform(0.11, 0.28)),
            contrast=float(rng.uniform(1.25, 1.9)),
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
    gain = float(p.exposure)
    if p.auto_exposure > 0:
        wgt = np.exp(-_radius2(h, w) * 3.0)
        lum = rgb[..., 0] * 0.2126 + rgb[..., 1] * 0.7152 + rgb[..., 2] * 0.0722
        gain *= p.auto_exposure / max(float((lum * wgt).sum() / wgt.sum()), 1e-4)
    img = rgb.astype(np.float32) * (np.float32(gain) * np.asarray(p.white_balance, np.float32))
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
    lut = (np.arange(4096) / 4095.0) ** (1.0 / p.gamma)
    if p.contrast != 1.0:
        lut = np.clip(0.5 + (lut - 0.5) * p.contrast, 0.0, 1.0)
    lut = p.black + (p.white - p.black) * lut
    lut = np.clip(lut * 255.0 + 0.5, 0, 255).astype(np.uint8)
    out = lut[q]
    if p.jpeg_quality:
        ok, buf = cv2.imencode(".jpg", out[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, p.jpeg_quality])
        if ok:
            out = cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1]
    return np.ascontiguousarray(out)
