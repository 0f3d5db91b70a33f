"""Procedural textures and distractor meshes for the synthetic generator (no image sets needed).

Every function takes an explicit ``numpy.random.Generator`` and draws from it in a fixed order, so
equal seeds give equal pixels. Textures are HxWx3 uint8 RGB.

Texture kinds: value noise (multi-octave, mapped through a random palette), stripes, checker,
marker board (checker whose white squares hold random binary markers, like the LM-O board), linear /
radial gradients, random shape clutter, wood-like rings; a second kind is sometimes blended in and a
grain of noise is added.

Real photographs: :class:`PhotoSource` lists the images of a folder (``crt6d synth --backgrounds DIR``,
e.g. made by ``scripts/collect_backgrounds.sh``) and cuts random crops from them (random size,
position, flip and quarter turn), used as backgrounds, table / wall textures and distractor colours;
:func:`scene_texture` picks a photo crop with probability ``photo_fraction``, else a procedural one.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import cv2
import numpy as np

from crt6d.model.data.mesh import Mesh
from crt6d.model.data.procedural import box_mesh, lathe_mesh, voxel_mesh

__all__ = ["random_colour", "random_texture", "marker_board", "texture_colours", "random_distractor",
           "PhotoSource", "scene_texture", "TEXTURE_KINDS", "PHOTO_EXTS"]

PHOTO_MEAN_GREY = (80.0, 175.0)  # photo textures are rescaled to a mean grey drawn from this range
PHOTO_EXTS = (".jpg", ".jpeg", ".png", ".webp", ".bmp", ".tif", ".tiff")

TEXTURE_KINDS = ("noise", "stripes", "checker", "markers", "gradient", "shapes", "wood")


def random_colour(rng: np.random.Generator, v_range=(0.3, 1.0)) -> np.ndarray:
    """Random RGB in [0,1] via HSV (uniform hue, saturation U(0, 0.9), value in ``v_range``)."""
    h, s, v = rng.uniform(0, 180), rng.uniform(0, 0.9), rng.uniform(*v_range)
    hsv = np.array([[[h, s * 255, v * 255]]], np.float32)
    return cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB)[0, 0].astype(np.float64) / 255.0


def _value_noise(rng, size: int, octaves: int = 4, base: int = 4) -> np.ndarray:
    out = np.zeros((size, size), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        g = base * 2 ** o
        grid = rng.random((g + 1, g + 1)).astype(np.float32)
        out += amp * cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= 0.5
    out /= total
    return np.clip((out - out.min()) / max(float(out.max() - out.min()), 1e-6), 0, 1)


def _palette(rng, t: np.ndarray, n: int = 3) -> np.ndarray:
    cols = np.stack([random_colour(rng) for _ in range(n)]).astype(np.float32)
    x = np.clip(t, 0, 1) * (n - 1)
    i = np.minimum(np.floor(x).astype(int), n - 2)
    w = (x - i)[..., None]
    return cols[i] * (1 - w) + cols[i + 1] * w


def _coords(size: int):
    y, x = np.mgrid[0:size, 0:size].astype(np.float32)
    return x / size, y / size


def _marker(rng, img: np.ndarray, x0: float, y0: float, side: float, bits: int = 4) -> None:
    """Draw a square binary marker (black border + random bits) into a grey image."""
    img[int(y0):int(y0 + side), int(x0):int(x0 + side)] = 20
    code = rng.random((bits, bits)) < 0.5
    step = side / (bits + 2)
    for a in range(bits):
        for b in range(bits):
            if code[a, b]:
                bx, by = x0 + (b + 1) * step, y0 + (a + 1) * step
                img[int(by):int(by + step), int(bx):int(bx + step)] = 235


def marker_frame(rng: np.random.Generator, size: int = 512) -> np.ndarray:
    """LM-O-like board: a ring of markers around a white (or printed) centre."""
    n = int(rng.integers(5, 9))
    img = np.full((size, size), 235, np.uint8)
    cell = size / n
    for i in range(n):
        for j in range(n):
            if i in (0, n - 1) or j in (0, n - 1):
                _marker(rng, img, j * cell + 0.12 * cell, i * cell + 0.12 * cell, 0.76 * cell, int(rng.integers(3, 6)))
    rgb = np.repeat(img[..., None], 3, axis=2)
    if rng.random() < 0.4:  # something printed in the middle
        inner = _one_texture(rng, "shapes", int(size - 2.4 * cell))
        o = int(1.2 * cell)
        rgb[o:o + inner.shape[0], o:o + inner.shape[1]] = np.clip(inner * 255, 0, 255).astype(np.uint8)
    return rgb


def marker_board(rng: np.random.Generator, size: int = 512, squares: int | None = None) -> np.ndarray:
    """Black-and-white board: a checker whose white squares hold random 4x4-bit markers, or (half of
    the time, when ``squares`` is not given) a ring of markers like the LM-O board."""
    if squares is None and rng.random() < 0.5:
        return marker_frame(rng, size)
    n = int(squares or rng.integers(4, 11))
    cell = size / n
    img = np.full((size, size), 235, np.uint8)
    for i in range(n):
        for j in range(n):
            x0, y0 = int(round(j * cell)), int(round(i * cell))
            x1, y1 = int(round((j + 1) * cell)), int(round((i + 1) * cell))
            if (i + j) % 2 == 0:
                img[y0:y1, x0:x1] = 20
                continue
            m = 0.2 * cell  # white margin, then a black marker border + 4x4 bits
            mx0, my0, mx1, my1 = x0 + m, y0 + m, x1 - m, y1 - m
            img[int(my0):int(my1), int(mx0):int(mx1)] = 20
            bits = rng.random((4, 4)) < 0.5
            step = (mx1 - mx0) / 6
            for a in range(4):
                for b in range(4):
                    if bits[a, b]:
                        bx, by = mx0 + (b + 1) * step, my0 + (a + 1) * step
                        img[int(by):int(by + step), int(bx):int(bx + step)] = 235
    rgb = np.repeat(img[..., None], 3, axis=2)
    return rgb


def _one_texture(rng, kind: str, size: int) -> np.ndarray:
    x, y = _coords(size)
    if kind == "noise":
        t = _value_noise(rng, size, octaves=int(rng.integers(2, 6)), base=int(rng.integers(2, 8)))
        return _palette(rng, t, int(rng.integers(2, 5)))
    if kind == "stripes":
        th = rng.uniform(0, np.pi)
        f = rng.uniform(2, 24)
        s = np.sin(2 * np.pi * f * (x * math.cos(th) + y * math.sin(th)) + rng.uniform(0, 6.3))
        hard = rng.random() < 0.6
        t = (s > rng.uniform(-0.5, 0.5)).astype(np.float32) if hard else 0.5 + 0.5 * s
        return _palette(rng, t, 2)
    if kind == "checker":
        n = int(rng.integers(2, 16))
        t = ((np.floor(x * n) + np.floor(y * n)) % 2).astype(np.float32)
        return _palette(rng, t, 2)
    if kind == "markers":
        return marker_board(rng, size).astype(np.float32) / 255.0
    if kind == "gradient":
        if rng.random() < 0.5:
            th = rng.uniform(0, 2 * np.pi)
            t = (x - 0.5) * math.cos(th) + (y - 0.5) * math.sin(th) + 0.5
        else:
            cx, cy = rng.uniform(0, 1, 2)
            t = np.hypot(x - cx, y - cy) * rng.uniform(0.8, 2.0)
        return _palette(rng, t, int(rng.integers(2, 4)))
    if kind == "shapes":
        img = np.empty((size, size, 3), np.float32)
        img[:] = random_colour(rng)
        for _ in range(int(rng.integers(5, 40))):
            col = tuple(float(c) for c in random_colour(rng))
            p = rng.integers(0, size, 2)
            r = int(rng.integers(size // 40 + 1, size // 4))
            shape = rng.integers(0, 3)
            if shape == 0:
                cv2.circle(img, (int(p[0]), int(p[1])), r, col, -1)
            elif shape == 1:
                q = p + rng.integers(-r, r + 1, 2)
                cv2.rectangle(img, (int(p[0]), int(p[1])), (int(q[0]), int(q[1])), col, -1)
            else:
                q = rng.integers(0, size, 2)
                cv2.line(img, (int(p[0]), int(p[1])), (int(q[0]), int(q[1])), col, int(rng.integers(1, 8)))
        return img
    if kind == "wood":
        n = _value_noise(rng, size, 3, 3)
        cx, cy = rng.uniform(-1, 2, 2)
        r = np.hypot(x - cx, (y - cy) * rng.uniform(0.1, 0.5)) * rng.uniform(10, 40) + 4 * n
        t = 0.5 + 0.5 * np.sin(r)
        base = random_colour(rng, (0.3, 0.8))
        dark = base * rng.uniform(0.4, 0.8)
        return (dark[None, None] * (1 - t[..., None]) + base[None, None] * t[..., None]).astype(np.float32)
    raise ValueError(f"unknown texture kind {kind!r}")


def random_texture(rng: np.random.Generator, size: int = 256, kind: str | None = None) -> np.ndarray:
    """One random texture (HxWx3 uint8, RGB); ``kind`` from :data:`TEXTURE_KINDS` or random."""
    kind = kind or TEXTURE_KINDS[int(rng.integers(len(TEXTURE_KINDS)))]
    img = _one_texture(rng, kind, size)
    if rng.random() < 0.3:
        other = TEXTURE_KINDS[int(rng.integers(len(TEXTURE_KINDS)))]
        w = rng.uniform(0.2, 0.6)
        img = (1 - w) * img + w * _one_texture(rng, other, size)
    grain = rng.uniform(0, 0.08)
    img = img * (1 - grain + grain * 2 * rng.random((size, size, 1), dtype=np.float32))
    return np.clip(img * 255 + 0.5, 0, 255).astype(np.uint8)


def texture_colours(rng: np.random.Generator, mesh: Mesh, texture: np.ndarray, scale_mm: float) -> np.ndarray:
    """Per-vertex colours [V,3] uint8 from ``texture`` by tri-planar projection (dominant normal
    axis picks the plane; ``scale_mm`` = texture period on the surface)."""
    v = mesh.vertices.astype(np.float64)
    n = mesh.normals if mesh.normals is not None else np.tile([0.0, 0.0, 1.0], (len(v), 1))
    axis = np.argmax(np.abs(n), axis=1)
    off = rng.uniform(0, scale_mm, 3)
    u_ax = np.array([1, 2, 0])[axis]
    v_ax = np.array([2, 0, 1])[axis]
    u = (v[np.arange(len(v)), u_ax] + off[u_ax]) / scale_mm
    w = (v[np.arange(len(v)), v_ax] + off[v_ax]) / scale_mm
    h, wdt = texture.shape[:2]
    ui = (np.mod(u, 1.0) * (wdt - 1)).astype(int)
    vi = (np.mod(w, 1.0) * (h - 1)).astype(int)
    return texture[vi, ui]


class PhotoSource:
    """The photographs in ``folder`` (sorted by name, so a seed picks the same crops everywhere);
    decoded lazily, at most ``max_side`` px on the longest side, and kept in memory."""

    def __init__(self, folder: str | os.PathLike, max_side: int = 1280) -> None:
        d = Path(folder)
        if not d.is_dir():
            raise FileNotFoundError(f"backgrounds folder not found: {d}")
        self.paths = sorted(p for p in d.rglob("*") if p.suffix.lower() in PHOTO_EXTS and p.is_file())
        if not self.paths:
            raise FileNotFoundError(f"no images ({', '.join(PHOTO_EXTS)}) in {d}")
        self.max_side = int(max_side)
        self._cache: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self.paths)

    def image(self, i: int) -> np.ndarray:
        """Photo ``i`` as HxWx3 uint8 RGB."""
        img = self._cache.get(i)
        if img is None:
            bgr = cv2.imread(str(self.paths[i]), cv2.IMREAD_COLOR)
            if bgr is None:
                raise OSError(f"could not read {self.paths[i]}")
            h, w = bgr.shape[:2]
            sc = self.max_side / max(h, w)
            if sc < 1:
                bgr = cv2.resize(bgr, (max(1, round(w * sc)), max(1, round(h * sc))), interpolation=cv2.INTER_AREA)
            img = np.ascontiguousarray(bgr[..., ::-1])
            self._cache[i] = img
        return img

    def crop(self, rng: np.random.Generator, width: int, height: int | None = None,
             scale: tuple[float, float] = (0.2, 1.0)) -> np.ndarray:
        """A random crop (side ``scale`` x the photo's shorter side, aspect of the output), randomly
        flipped and (square outputs) turned, resized to ``height`` x ``width`` RGB uint8."""
        height = width if height is None else height
        img = self.image(int(rng.integers(len(self.paths))))
        h, w = img.shape[:2]
        aspect = width / height
        ch = rng.uniform(*scale) * min(h, w / aspect)
        cw = ch * aspect
        x0, y0 = int(rng.uniform(0, w - cw + 1)), int(rng.uniform(0, h - ch + 1))
        sub = img[y0:y0 + max(1, int(round(ch))), x0:x0 + max(1, int(round(cw)))]
        interp = cv2.INTER_AREA if sub.shape[1] > width else cv2.INTER_LINEAR
        out = cv2.resize(sub, (width, height), interpolation=interp)
        if rng.random() < 0.5:
            out = out[:, ::-1]
        if width == height and rng.random() < 0.5:
            out = np.rot90(out, int(rng.integers(1, 4)))
        return np.ascontiguousarray(out)


def scene_texture(rng: np.random.Generator, size: int, photos: PhotoSource | None = None,
                  photo_fraction: float = 0.5, height: int | None = None,
                  with_kind: bool = False) -> np.ndarray | tuple[np.ndarray, bool]:
    """A photo crop (probability ``photo_fraction``, when ``photos`` is given; its mean grey rescaled to
    U(:data:`PHOTO_MEAN_GREY`), factor 0.7-3) or a procedural texture, ``size`` wide (``height`` high, default square). ``with_kind``: -> (texture, is_photo)."""
    is_photo = photos is not None and rng.random() < photo_fraction
    if is_photo:
        tex = photos.crop(rng, size, height)
        # a photo of a dark scene is not a dark material: rescale to a drawn mean grey level
        mean = float(cv2.cvtColor(tex, cv2.COLOR_RGB2GRAY).mean())
        gain = float(np.clip(rng.uniform(*PHOTO_MEAN_GREY) / max(mean, 1.0), 0.7, 3.0))
        tex = np.clip(tex.astype(np.float32) * gain + 0.5, 0, 255).astype(np.uint8)
    else:
        tex = random_texture(rng, size)
        if height is not None and height != size:
            tex = cv2.resize(tex, (size, height), interpolation=cv2.INTER_LINEAR)
    return (tex, is_photo) if with_kind else tex


def random_distractor(rng: np.random.Generator, photos: PhotoSource | None = None,
                      photo_fraction: float = 0.5) -> Mesh:
    """A random closed primitive (box, cylinder, cone, sphere, capsule, ring-free voxel blob, bowl-like
    lathe), 25-260 mm, coloured with a random texture (a photo crop with ``photo_fraction``)."""
    kind = int(rng.integers(0, 6))
    s = rng.uniform(25, 220, 3)
    if kind == 0:
        step = max(4.0, float(s.max()) / 25)
        mesh = box_mesh(s, step=step)
    elif kind in (1, 2, 3):
        r, h = s[0] / 2, s[2]
        if kind == 1:  # cylinder
            prof = [(0, -h / 2), (r, -h / 2), (r, h / 2), (0, h / 2)]
        elif kind == 2:  # cone / frustum
            prof = [(0, -h / 2), (r, -h / 2), (r * rng.uniform(0, 0.7), h / 2), (0, h / 2)]
            if prof[2][0] < 1:
                prof = prof[:2] + [(0, h / 2)]
        else:  # sphere / ellipsoid
            a = np.linspace(-np.pi / 2, np.pi / 2, 17)
            prof = [(0.0, -h / 2)] + [(r * math.cos(t), h / 2 * math.sin(t)) for t in a[1:-1]] + [(0.0, h / 2)]
        n_seg = int(rng.choice([5, 6, 8, 24, 32]))
        mesh = lathe_mesh(prof, n_seg=n_seg, step=max(4.0, float(max(r, h)) / 20), smooth=n_seg > 8)
    elif kind == 4:  # random voxel blob (face-connected growth avoids edge-only contacts mostly)
        occ = np.zeros((4, 4, 4), bool)
        p = np.array([1, 1, 0])
        occ[tuple(p)] = True
        for _ in range(int(rng.integers(2, 9))):
            d = np.zeros(3, int)
            d[rng.integers(0, 3)] = rng.choice([-1, 1])
            p = np.clip(p + d, 0, 3)
            occ[tuple(p)] = True
        occ = _fill_edge_contacts(occ)
        cell = rng.uniform(20, 60, 3)
        mesh = voxel_mesh(occ, cell, step=max(4.0, float(cell.max()) / 6))
    else:  # capsule-ish lathe with a waist
        r, h = s[0] / 2, s[2]
        prof = [(0, -h / 2), (r, -h / 2), (r * rng.uniform(0.3, 0.9), 0.0), (r * rng.uniform(0.5, 1.0), h / 2),
                (0, h / 2)]
        mesh = lathe_mesh(prof, n_seg=24, step=max(4.0, float(max(r, h)) / 20))
    tex = scene_texture(rng, 128, photos, photo_fraction)
    colours = texture_colours(rng, mesh, tex, rng.uniform(30, 200))
    return Mesh(mesh.vertices, mesh.faces, colours, mesh.normals)


def _fill_edge_contacts(occ: np.ndarray) -> np.ndarray:
    """Add cells until no two occupied cells touch only along an edge (keeps the surface manifold)."""
    occ = occ.copy()
    changed = True
    while changed:
        changed = False
        idx = np.argwhere(occ)
        for a in idx:
            for b in idx:
                d = b - a
                if np.abs(d).sum() == 2 and np.abs(d).max() == 1:  # edge neighbours
                    ax = np.nonzero(d)[0]
                    c1 = a.copy()
                    c1[ax[0]] += d[ax[0]]
                    c2 = a.copy()
                    c2[ax[1]] += d[ax[1]]
                    if not occ[tuple(c1)] and not occ[tuple(c2)]:
                        occ[tuple(c1)] = True
                        changed = True
    return occ
