"""Training samples: one square crop per visible GT instance of one or more BOP datasets, with exact targets.

Per sample (``TrainSamples.sample``), in this order:

1. Load the full RGB image (and the instance's ``mask_visib`` when a step below needs it).
2. In-plane rotation (p = ``AugmentConfig.p_inplane``): a camera roll by theta about the optical axis,
   ``R' = Rz R``, ``t' = Rz t``; the image (and mask) are warped by the exact homography
   ``H = K Rz K^-1`` of the full image, so K is unchanged and every label stays exact (no crop-centre
   approximation). The warp is composed with the crop of step 4 into one perspective warp to s x s.
   The 2D box is then re-measured: ``bbox="obj"``: the bounds of the projected model points; ``"visib"``:
   the bounds of the warped mask when there is one, else the intersection of the warped box corners'
   bounds with the bounds of the projected model points (a superset of the visible box).
3. Dynamic Zoom-In (CDPN; paper: "uniform perturbations to the center and scale"): with the instance
   box (x, y, w, h) (``bbox_visib`` by default, what a detector sees), ``cx = x + w/2 + U(-a, a) w``,
   ``cy = y + h/2 + U(-a, a) h``, ``side = scale * max(w, h) * U(1 - b, 1 + b)``; defaults a = b = 0.25,
   scale = 1.2 (the test-time enlargement, so train and test crops agree on average).
4. Crop with :func:`crt6d.model.crop.crop_image` to s x s; background replacement (only with a
   ``mask_visib``): the cropped mask, bilinearly resampled, is the alpha of a blend over a crop of a
   real photo (``AugmentConfig.background_dir``), a procedural background or a random region of another
   training image. Object appearance (p = ``AugmentConfig.p_object_appearance``, only with a
   ``mask_visib``): the object's own pixels get a new surface appearance (:func:`crt6d.model.data.augment.
   object_appearance`).
5. Photometric: colour jitter, Gaussian or motion blur, sensor noise (on the crop).
6. Targets with :mod:`crt6d.model.geometry` (float64, then float32): ``gamma = t_to_gamma(t, box, K, s)``,
   ``rot6d_allo = matrix_to_rot6d(ego_to_allo(R, t))``, ``kp2d`` = keypoints projected with the crop K.

Determinism: the random stream of a sample is ``numpy.random.default_rng((seed, epoch, index))``, and the
sampler (:class:`EpochSampler`, in the main process) encodes the epoch into the index it hands out, so an
epoch's batches are identical for a given seed whatever the number of workers (and persistent workers
need no re-seeding).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from crt6d.model import geometry as geo
from crt6d.model.crop import crop_affine, crop_image, crop_intrinsics_np, square_box_np
from crt6d.model.data import augment as aug
from crt6d.model.data.augment import AugmentConfig
from crt6d.model.data.bop import BopDataset, BopImage, GtInstance, VisibilityFilter
from crt6d.model.inference import BOX_SCALE, crop_box, crop_detections, pack_images
from crt6d.model.objects import ObjectSet

__all__ = [
    "AugmentConfig",
    "EpochSampler",
    "SampleConfig",
    "TrainSamples",
    "ZoomInConfig",
    "build_train_loader",
    "crop_detection",
    "make_test_input",
]


@dataclass(frozen=True)
class ZoomInConfig:
    """Dynamic Zoom-In: centre shift U(-shift, shift) * (w, h); side = scale * max(w, h) * U(1 -/+ scale_jitter)."""

    scale: float = 1.2
    shift: float = 0.25
    scale_jitter: float = 0.25

    def __post_init__(self) -> None:
        if self.scale <= 0 or not 0 <= self.scale_jitter < 1 or self.shift < 0:
            raise ValueError(f"bad ZoomInConfig {self}")


@dataclass(frozen=True)
class SampleConfig:
    """What a training sample is. ``zoom=None``: the test-time box (no jitter); ``augment=None``: no
    augmentation. ``bbox``: which GT box drives the crop, ``"visib"`` (default) or ``"obj"``."""

    input_size: int = 256
    min_visib_fract: float = 0.1
    min_px_count_visib: int = 0
    bbox: str = "visib"
    zoom: ZoomInConfig | None = field(default_factory=ZoomInConfig)
    augment: AugmentConfig | None = field(default_factory=AugmentConfig)
    aux_stride: int = 0

    def __post_init__(self) -> None:
        if self.aux_stride and (self.aux_stride < 1 or self.input_size % self.aux_stride):
            raise ValueError(f"SampleConfig.aux_stride must divide input_size, got {self.aux_stride}")
        if self.bbox not in ("visib", "obj"):
            raise ValueError(f"SampleConfig.bbox must be 'visib' or 'obj', got {self.bbox!r}")
        if self.input_size < 8:
            raise ValueError(f"SampleConfig.input_size too small: {self.input_size}")


# ----------------------------------------------------------------------------------------- geometry helpers
def _points_bbox(pts: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> np.ndarray | None:
    """(x0, y0, x1, y1) bounds of model points projected with (R, t, K); None if behind the camera."""
    cam = pts @ R.T + t
    if (cam[:, 2] <= 1.0).any():
        return None
    uv = (cam / cam[:, 2:3]) @ K.T
    return np.array([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])


def _mask_bbox(mask: np.ndarray, H: np.ndarray | None = None) -> np.ndarray | None:
    """(x0, y0, x1, y1) bounds of the mask's pixel centres, optionally mapped by the homography H."""
    nz = cv2.findNonZero((mask > 127).astype(np.uint8))
    if nz is None:
        return None
    pts = nz.reshape(-1, 2).astype(np.float64)  # [N,2] (x, y)
    if H is not None:
        q = pts @ H[:2, :2].T + H[:2, 2]
        pts = q / (pts @ H[2, :2] + H[2, 2])[:, None]
    return np.array([pts[:, 0].min(), pts[:, 1].min(), pts[:, 0].max(), pts[:, 1].max()])


def _crop(img: np.ndarray, box: np.ndarray, s: int, H: np.ndarray | None,
          interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
    """crop_image of ``img`` warped by ``H`` (None: no warp). Unless the crop shrinks by more than 2x
    (then crop_image's anti-aliasing path on the fully warped image), the roll and the crop are one
    perspective warp straight to s x s: one interpolation, and no full-size intermediate image.
    ``INTER_NEAREST`` (depth) always warps directly."""
    if H is None:
        return crop_image(img, box, s, interpolation)
    M = np.vstack([crop_affine(box, s), [0.0, 0.0, 1.0]]) @ H
    if s / float(box[2]) < 0.5 and interpolation == cv2.INTER_LINEAR:
        return crop_image(aug.warp_homography(img, H), box, s)
    return cv2.warpPerspective(img, M, (s, s), flags=interpolation, borderMode=cv2.BORDER_CONSTANT,
                               borderValue=0)


def _aux_targets(depth: np.ndarray | None, mask: np.ndarray | None, R: np.ndarray, t: np.ndarray,
                 Kc: np.ndarray, diameter: float, s: int, stride: int) -> dict:
    """Dense auxiliary targets on the s/stride grid from the crop's depth (mm, 0 = none) and visible
    mask (uint8 0/255), both s x s or None: ``aux_mask`` [1,g,g] = visible fraction of each cell; ``xyz``
    [3,g,g] = mean model coordinates / diameter of the cell's visible pixels with depth
    (``R^T (d K_c^-1 [u, v, 1] - t)``); ``xyz_weight`` [1,g,g] = 1 where more than half of the cell has
    both; ``aux_mask_weight`` [] = 0 without a mask (the mask target is then unknown, not empty).
    Without depth (or mask) the corresponding weights are 0."""
    g = s // stride
    vis = (mask > 127).astype(np.float32) if mask is not None else np.zeros((s, s), np.float32)
    frac = vis.reshape(g, stride, g, stride).mean(axis=(1, 3))
    xyz = np.zeros((3, g, g), np.float32)
    wgt = np.zeros((1, g, g), np.float32)
    if depth is not None and mask is not None:
        ok = vis * (depth > 0)
        v, u = np.mgrid[0:s, 0:s].astype(np.float64)
        rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(Kc).T  # [s,s,3], z = 1
        cam = rays * depth[..., None].astype(np.float64)
        model = (cam - t) @ R / diameter  # row-vector form of R^T (X - t)
        okc = ok.reshape(g, stride, g, stride)
        n = okc.sum(axis=(1, 3))
        summed = (model * ok[..., None]).reshape(g, stride, g, stride, 3).sum(axis=(1, 3))
        xyz = (summed / np.maximum(n, 1)[..., None]).transpose(2, 0, 1).astype(np.float32)
        wgt = (n > 0.5 * stride * stride).astype(np.float32)[None]
    return {"aux_mask": torch.from_numpy(frac[None].astype(np.float32)), "xyz": torch.from_numpy(xyz),
            "xyz_weight": torch.from_numpy(wgt),
            "aux_mask_weight": torch.tensor(1.0 if mask is not None else 0.0)}


def _to_xywh(b: np.ndarray) -> np.ndarray:
    return np.array([b[0], b[1], b[2] - b[0], b[3] - b[1]], dtype=np.float64)


def _targets(R: np.ndarray, t: np.ndarray, box: np.ndarray, K: np.ndarray, kp: np.ndarray, s: int) -> dict:
    """All label tensors from one pose (float64 maths, float32 out)."""
    Rt = torch.from_numpy(R)[None]
    tt = torch.from_numpy(t)[None]
    bt = torch.from_numpy(box)[None]
    Kt = torch.from_numpy(K)[None]
    Kc = geo.crop_intrinsics(Kt, bt, s)
    out = {
        "box": bt[0],
        "K": Kt[0],
        "R": Rt[0],
        "t": tt[0],
        "gamma": geo.t_to_gamma(tt, bt, Kt, s)[0],
        "rot6d_allo": geo.matrix_to_rot6d(geo.ego_to_allo(Rt, tt))[0],
        "kp2d": geo.project_points(torch.from_numpy(kp.astype(np.float64))[None], Rt, tt, Kc)[0],
    }
    return {k: v.float() for k, v in out.items()}


def _image_tensor(crop: np.ndarray) -> torch.Tensor:
    """s x s x 3 uint8 RGB -> [3, s, s] float32 in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(crop.transpose(2, 0, 1))).float().div_(255.0)


# ----------------------------------------------------------------------------------------- decode cache
class DecodeCache:
    """Decoded images kept in memory up to ``max_bytes`` (first come, first kept; nothing evicted).

    Decoding dominates the cost of a training sample (a 16-bit depth PNG alone is ~10 ms), and training
    revisits every image each epoch, so keeping what was decoded roughly halves the loader's CPU time
    from the second epoch on. Masks are stored bit-packed. Each DataLoader worker has its own cache.
    Purely a speed-up: a sample is the same with or without it."""

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = int(max_bytes)
        self.used = 0
        self._store: dict = {}

    def get(self, key, load, pack: bool = False) -> np.ndarray:
        hit = self._store.get(key)
        if hit is not None:
            if pack:
                arr, shape = hit
                return np.unpackbits(arr, count=shape[0] * shape[1]).reshape(shape).astype(bool)
            return hit
        value = load()
        stored = (np.packbits(value.ravel()), value.shape) if pack else value
        size = stored[0].nbytes if pack else value.nbytes
        if self.used + size <= self.max_bytes:
            if not pack:
                value.setflags(write=False)
            self._store[key] = stored
            self.used += size
        return value


# ----------------------------------------------------------------------------------------- dataset
class TrainSamples(Dataset):
    """torch Dataset of training crops over ``datasets`` for the objects in ``objects``.

    ``len`` = number of accepted instances (visib_fract >= ``config.min_visib_fract``, px_count_visib >=
    ``config.min_px_count_visib``, object in ``objects``, non-empty box, t_z > 0). Index ``k`` means
    instance ``k % len`` in epoch ``k // len`` (see :class:`EpochSampler`).

    Item (dict of tensors; default collate stacks them):
      image [3,s,s] float32 RGB in [0,1]; obj_idx [] long (index into ``objects``); obj_id [] long;
      box [3] (cx, cy, side) full-image px; K [3,3] full image; R [3,3] egocentric model->camera;
      t [3] mm; gamma [3] (geometry.t_to_gamma); rot6d_allo [6]; kp2d [K,2] crop px (pixel centres at
      integers); meta [4] long (dataset index, scene_id, im_id, gt_id).
    """

    def __init__(self, datasets: Sequence[BopDataset] | BopDataset, objects: ObjectSet,
                 config: SampleConfig | None = None, seed: int = 0, cache_mb: int = 0) -> None:
        self.datasets = [datasets] if isinstance(datasets, BopDataset) else list(datasets)
        self.cache = DecodeCache(cache_mb * 1024 * 1024) if cache_mb > 0 else None
        self.objects = objects
        self.config = config or SampleConfig()
        self.seed = int(seed)
        filt = VisibilityFilter(self.config.min_visib_fract, self.config.min_px_count_visib,
                                frozenset(objects.obj_ids))
        items = []
        for di, ds in enumerate(self.datasets):
            for ii, im in enumerate(ds):
                for inst in im.visible(filt):
                    b = inst.bbox_visib if self.config.bbox == "visib" else inst.bbox_obj
                    if (b is not None and (b[2] <= 0 or b[3] <= 0)) or inst.t[2] <= 0:
                        continue
                    items.append((di, ii, inst.gt_id))
        self._items = np.asarray(items, dtype=np.int64).reshape(-1, 3)

    def __len__(self) -> int:
        return len(self._items)

    def dataset_index(self) -> np.ndarray:
        """[len] index of the BopDataset of each item (for per-dataset sampling weights)."""
        return self._items[:, 0].copy()

    def record(self, i: int) -> tuple[int, BopImage, GtInstance]:
        di, ii, gi = (int(v) for v in self._items[i])
        im = self.datasets[di][ii]
        return di, im, im.instances[gi]

    def __getitem__(self, k: int) -> dict[str, torch.Tensor]:
        n = len(self._items)
        i, epoch = int(k) % n, int(k) // n
        return self.sample(i, np.random.default_rng((self.seed, epoch, i)))

    def _load(self, key, load, pack: bool = False) -> np.ndarray:
        return load() if self.cache is None else self.cache.get(key, load, pack)

    # -- one sample
    def _base_bbox(self, inst: GtInstance, oidx: int, R, t, K) -> np.ndarray | None:
        b = inst.bbox_visib if self.config.bbox == "visib" else inst.bbox_obj
        if b is not None:
            x, y, w, h = (float(v) for v in b)
            return np.array([x, y, x + w, y + h])
        return _points_bbox(self.objects.model_points[oidx].astype(np.float64), R, t, K)

    def sample(self, i: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        cfg, A = self.config, self.config.augment
        s = cfg.input_size
        di, im, inst = self.record(i)
        oidx = self.objects.index_of(inst.obj_id)
        img = self._load(("bgr", im.rgb_path), im.load_bgr)  # channels flipped on the crop, not the full image
        K, R, t = im.K.astype(np.float64), inst.R.astype(np.float64), inst.t.astype(np.float64)
        pts = self.objects.model_points[oidx].astype(np.float64)

        rotate = A is not None and A.p_inplane > 0 and rng.random() < A.p_inplane
        replace_bg = (A is not None and inst.mask_visib_path is not None and A.p_background > 0
                      and rng.random() < A.p_background)
        restyle = (A is not None and inst.mask_visib_path is not None and A.p_object_appearance > 0
                   and rng.random() < A.p_object_appearance)
        mask = None
        aux = cfg.aux_stride > 0
        if replace_bg or restyle or ((rotate or aux) and inst.mask_visib_path is not None):
            mask = self._load(("mask", inst.mask_visib_path), inst.load_mask_visib, pack=True).astype(np.uint8) * 255

        bbox = self._base_bbox(inst, oidx, R, t, K)  # (x0, y0, x1, y1)
        H = None  # in-plane roll homography (old image px -> new image px)
        if rotate:
            theta = math.radians(rng.uniform(-A.inplane_max_deg, A.inplane_max_deg))
            Rz, H = aug.inplane_rotation(K, theta)
            R, t = Rz @ R, Rz @ t
            new = None
            if cfg.bbox == "obj":
                new = _points_bbox(pts, R, t, K)
            elif mask is not None:
                new = _mask_bbox(mask, H)
            if new is None and bbox is not None:
                c = np.array([[bbox[0], bbox[1], 1], [bbox[2], bbox[1], 1], [bbox[0], bbox[3], 1],
                              [bbox[2], bbox[3], 1]]) @ H.T
                c = c[:, :2] / c[:, 2:3]
                new = np.array([c[:, 0].min(), c[:, 1].min(), c[:, 0].max(), c[:, 1].max()])
                pb = _points_bbox(pts, R, t, K)
                if pb is not None:
                    both = np.array([max(new[0], pb[0]), max(new[1], pb[1]), min(new[2], pb[2]), min(new[3], pb[3])])
                    if both[2] > both[0] and both[3] > both[1]:
                        new = both
            bbox = new
        if bbox is None:  # no usable box (object behind camera after all?): centre on the projection
            bbox = _points_bbox(pts, R, t, K)
            if bbox is None:
                raise ValueError(f"instance {im.key} gt {inst.gt_id} has no usable 2D box")
        box = self._zoom_box(_to_xywh(bbox), rng)

        crop = np.ascontiguousarray(_crop(img, box, s, H)[:, :, ::-1])  # RGB
        alpha = _crop(mask, box, s, H) if (replace_bg or restyle) else None
        if restyle:
            crop = aug.object_appearance(crop, alpha, rng)
        if replace_bg:
            crop = aug.composite(crop, self._background(rng, s), alpha)
        if A is not None:
            crop = self._photometric(crop, rng, A)

        out = _targets(R, t, box, K, self.objects.keypoints[oidx], s)
        if aux:
            depth = (_crop(self._load(("depth", im.depth_path), im.load_depth), box, s, H, cv2.INTER_NEAREST)
                     if im.depth_path is not None else None)
            mcrop = _crop(mask, box, s, H) if mask is not None else None
            out.update(_aux_targets(depth, mcrop, R, t, crop_intrinsics_np(K, box, s),
                                    float(self.objects.diameters[oidx]), s, cfg.aux_stride))
        out["image"] = _image_tensor(crop)
        out["obj_idx"] = torch.tensor(oidx, dtype=torch.long)
        out["obj_id"] = torch.tensor(inst.obj_id, dtype=torch.long)
        out["meta"] = torch.tensor([di, im.scene_id, im.im_id, inst.gt_id], dtype=torch.long)
        return out

    def _zoom_box(self, xywh: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        x, y, w, h = xywh
        w, h = max(w, 1.0), max(h, 1.0)
        Z = self.config.zoom
        if Z is None:
            return crop_box((x, y, w, h))  # the test-time crop
        cx = x + w / 2 + rng.uniform(-Z.shift, Z.shift) * w
        cy = y + h / 2 + rng.uniform(-Z.shift, Z.shift) * h
        side = Z.scale * max(w, h) * rng.uniform(1 - Z.scale_jitter, 1 + Z.scale_jitter)
        return np.array([cx, cy, side], dtype=np.float64)

    def _background(self, rng: np.random.Generator, s: int) -> np.ndarray:
        A = self.config.augment
        if A.background_dir and rng.random() < A.p_background_photo:
            photos = getattr(self, "_photos", None)
            if photos is None or photos[0] != A.background_dir:  # per process, decoded lazily
                from crt6d.model.data.synth_textures import PhotoSource

                photos = self._photos = (A.background_dir, PhotoSource(A.background_dir, max_side=640))
            return photos[1].crop(rng, s, scale=(0.15, 1.0))
        if rng.random() < A.p_background_image:
            _, im, _ = self.record(int(rng.integers(len(self._items))))
            other = self._load(("bgr", im.rgb_path), im.load_bgr)
            h, w = other.shape[:2]
            side = rng.uniform(0.2, 1.0) * min(h, w)
            cx, cy = rng.uniform(side / 2, w - side / 2), rng.uniform(side / 2, h - side / 2)
            bg = crop_image(other, (cx, cy, side), s)[:, :, ::-1]
            return bg if rng.random() < 0.5 else bg[:, ::-1].copy()
        return aug.procedural_background(rng, s)

    @staticmethod
    def _photometric(crop: np.ndarray, rng: np.random.Generator, A: AugmentConfig) -> np.ndarray:
        if rng.random() < A.p_color:
            crop = aug.color_jitter(crop, rng, A.brightness, A.contrast, A.saturation, A.hue)
        if rng.random() < A.p_gaussian_blur:
            crop = aug.gaussian_blur(crop, rng.uniform(*A.blur_sigma))
        elif rng.random() < A.p_motion_blur:
            crop = aug.motion_blur(crop, int(rng.integers(A.motion_length[0], A.motion_length[1] + 1)),
                                   rng.uniform(0, math.pi))
        if rng.random() < A.p_noise:
            crop = aug.sensor_noise(crop, rng, rng.uniform(*A.noise_sigma))
        return crop


# ----------------------------------------------------------------------------------------- sampling
class EpochSampler(Sampler[int]):
    """Hands out ``epoch * n + i`` so the dataset knows the epoch (see module docstring).

    Each ``iter()`` is the next epoch (start with :meth:`set_epoch`). ``weights`` (per item, optional):
    draw ``n`` items per epoch with replacement in proportion to them; else a permutation (``shuffle``)
    or the identity. The order depends only on (seed, epoch)."""

    def __init__(self, n: int, seed: int = 0, shuffle: bool = True, weights: np.ndarray | None = None) -> None:
        if n <= 0:
            raise ValueError("EpochSampler over an empty dataset (no visible instances?)")
        self.n, self.seed, self.shuffle = int(n), int(seed), shuffle
        self.weights = None if weights is None else np.asarray(weights, np.float64) / np.sum(weights)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return self.n

    def indices(self, epoch: int) -> np.ndarray:
        rng = np.random.default_rng((self.seed, 0x5A3D1E, epoch))
        if self.weights is not None:
            idx = rng.choice(self.n, size=self.n, replace=True, p=self.weights)
        elif self.shuffle:
            idx = rng.permutation(self.n)
        else:
            idx = np.arange(self.n)
        return idx + epoch * self.n

    def __iter__(self) -> Iterator[int]:
        epoch = self.epoch
        self.epoch += 1
        return iter(self.indices(epoch).tolist())


def _worker_init(_: int) -> None:
    """One torch thread per worker. (Not cv2.setNumThreads: after a fork from a parent that already ran
    a parallel cv2 call it deadlocks on the parent's dead thread pool; measured here.)"""
    torch.set_num_threads(1)


def build_train_loader(datasets: Sequence[BopDataset] | BopDataset, objects: ObjectSet, batch_size: int,
                       workers: int = 0, seed: int = 0, config: SampleConfig | None = None,
                       dataset_weights: Sequence[float] | None = None, shuffle: bool = True,
                       drop_last: bool = True, prefetch_factor: int = 2,
                       pin_memory: bool = False, multiprocessing_context: str | None = None) -> DataLoader:
    """DataLoader of :class:`TrainSamples` batches; iterate it once per epoch.

    ``dataset_weights`` (one per dataset): the share of each dataset in an epoch's draws (e.g. the paper's
    50% PBR), sampled with replacement; None = every instance once per epoch. Workers are persistent and
    single-threaded in torch; results are reproducible for a given ``seed`` whatever ``workers`` is.
    ``multiprocessing_context``: None = the platform default (fork on Linux: fast start, the datasets are
    shared copy-on-write); "spawn"/"forkserver" start clean interpreters (slower start, pickles the datasets).
    """
    samples = TrainSamples(datasets, objects, config, seed=seed)
    weights = None
    if dataset_weights is not None:
        if len(dataset_weights) != len(samples.datasets):
            raise ValueError(f"dataset_weights has {len(dataset_weights)} entries for {len(samples.datasets)} datasets")
        d = samples.dataset_index()
        counts = np.bincount(d, minlength=len(samples.datasets)).astype(np.float64)
        w = np.asarray(dataset_weights, np.float64)
        weights = w[d] / np.maximum(counts[d], 1.0)
    sampler = EpochSampler(len(samples), seed=seed, shuffle=shuffle, weights=weights)
    return DataLoader(
        samples,
        batch_size=batch_size,
        sampler=sampler,
        num_workers=workers,
        persistent_workers=workers > 0,
        worker_init_fn=_worker_init if workers > 0 else None,
        prefetch_factor=prefetch_factor if workers > 0 else None,
        drop_last=drop_last,
        pin_memory=pin_memory,
        multiprocessing_context=multiprocessing_context if workers > 0 else None,
    )


# ----------------------------------------------------------------------------------------- test time
def crop_detection(image: np.ndarray, bbox_xywh, s: int, scale: float = BOX_SCALE) -> tuple[np.ndarray, np.ndarray]:
    """Test-time crop of a detection (the inference core's, :func:`crt6d.model.inference.crop_detections`)
    -> (s x s x 3 uint8, box [3])."""
    (crop,), (box,) = crop_detections(image, [bbox_xywh], s, scale)
    return crop, box


def make_test_input(image: np.ndarray, K: np.ndarray, bbox_xywh, obj_idx: int, s: int,
                    scale: float = BOX_SCALE) -> dict[str, torch.Tensor]:
    """The network inputs for one detection (unbatched; stack or default-collate them), packed by the
    inference core: image [3,s,s] float32 in [0,1], obj_idx [] long, box [3], K [3,3] float32."""
    crop, box = crop_detection(image, bbox_xywh, s, scale)
    return {
        "image": pack_images(crop[None], channels_last=False)[0],
        "obj_idx": torch.tensor(int(obj_idx), dtype=torch.long),
        "box": torch.from_numpy(box).float(),
        "K": torch.from_numpy(np.asarray(K, np.float64)).float(),
    }
