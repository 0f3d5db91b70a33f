"""Reader for datasets in the BOP format (ours from ``crt6d synth``, real LM-O / YCB-V, ...).

Format: github.com/thodan/bop_toolkit ``docs/bop_datasets_format.md``. A *split folder* (``train_pbr``,
``test``, our ``real-dev``) holds scene folders named ``NNNNNN``; each scene has ``scene_camera.json``
(``cam_K`` row-major 3x3, ``depth_scale``), ``scene_gt.json`` (``cam_R_m2c`` row-major, ``cam_t_m2c`` mm,
``obj_id``), optionally ``scene_gt_info.json`` (``bbox_obj``, ``bbox_visib`` as [x, y, w, h],
``px_count_*``, ``visib_fract``), and image folders ``rgb/`` (png or jpg; ``gray/`` for grayscale
datasets), ``depth/`` (uint16, ``value * depth_scale`` = mm), ``mask/`` and ``mask_visib/``
(``IMID_GTID.png``).

Everything here is plain numpy/json/cv2 (no torch): records are built eagerly from the json files
(cheap), images are decoded only when ``load_*`` is called. Image ids are sorted numerically.

    ds = BopDataset("/data/lmo", "test")            # or BopDataset("/work/shared/lmo/real-dev")
    for im in ds.images():                          # BopImage, sorted by (scene_id, im_id)
        rgb = im.load_rgb()                         # HxWx3 uint8, RGB
        for inst in im.visible(VisibilityFilter(min_visib_fract=0.1)):
            inst.obj_id, inst.R, inst.t, inst.bbox_visib
    infos = ds.models_info()                        # {obj_id: ModelInfo}, from root/../models etc.
    targets = ds.test_targets()                     # test_targets_bop19.json
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = [
    "BopDataset",
    "BopImage",
    "GtInstance",
    "ModelInfo",
    "TestTarget",
    "VisibilityFilter",
    "find_models_dir",
    "read_models_info",
    "read_test_targets",
]

_SCENE_RE = re.compile(r"^\d{6}$")
_RGB_DIRS = ("rgb", "gray")
_IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".tif", ".tiff")


# ----------------------------------------------------------------------------------------- records
@dataclass(frozen=True)
class GtInstance:
    """One ground-truth object instance in one image.

    ``R`` [3,3] float64 model->camera, ``t`` [3] float64 mm. ``gt_id`` is the index in the image's
    ``scene_gt.json`` list (the ``GTID`` of the mask file names). The ``scene_gt_info`` fields are
    ``None`` when that file is absent. Boxes are ``(x, y, w, h)`` integer pixels as BOP writes them.
    """

    gt_id: int
    obj_id: int
    R: np.ndarray
    t: np.ndarray
    bbox_obj: tuple[int, int, int, int] | None = None
    bbox_visib: tuple[int, int, int, int] | None = None
    px_count_all: int | None = None
    px_count_valid: int | None = None
    px_count_visib: int | None = None
    visib_fract: float | None = None
    mask_path: Path | None = None
    mask_visib_path: Path | None = None

    def load_mask(self) -> np.ndarray:
        """Full-silhouette mask, HxW bool (raises if the dataset has no ``mask/``)."""
        return _read_mask(self.mask_path, "mask")

    def load_mask_visib(self) -> np.ndarray:
        """Visible-part mask, HxW bool (raises if the dataset has no ``mask_visib/``)."""
        return _read_mask(self.mask_visib_path, "mask_visib")


@dataclass(frozen=True)
class VisibilityFilter:
    """Which GT instances count as usable.

    A criterion whose field is missing from the dataset (no ``scene_gt_info.json``) is not applied:
    a threshold cannot reject what was never measured. ``obj_ids=None`` keeps every object.
    """

    min_visib_fract: float = 0.0
    min_px_count_visib: int = 0
    obj_ids: frozenset[int] | None = None

    def __post_init__(self) -> None:
        if self.obj_ids is not None and not isinstance(self.obj_ids, frozenset):
            object.__setattr__(self, "obj_ids", frozenset(int(o) for o in self.obj_ids))

    def accepts(self, inst: GtInstance) -> bool:
        if self.obj_ids is not None and inst.obj_id not in self.obj_ids:
            return False
        if inst.visib_fract is not None and inst.visib_fract < self.min_visib_fract:
            return False
        if inst.px_count_visib is not None and inst.px_count_visib < self.min_px_count_visib:
            return False
        return True


@dataclass(frozen=True)
class BopImage:
    """One image of one scene. ``K`` [3,3] float64; ``depth_scale``: depth png value * scale = mm."""

    scene_id: int
    im_id: int
    rgb_path: Path | None
    depth_path: Path | None
    K: np.ndarray
    depth_scale: float = 1.0
    instances: tuple[GtInstance, ...] = ()
    has_gt: bool = True

    @property
    def key(self) -> tuple[int, int]:
        return (self.scene_id, self.im_id)

    @property
    def is_gray(self) -> bool:
        return self.rgb_path is not None and self.rgb_path.parent.name == "gray"

    def load_rgb(self) -> np.ndarray:
        """HxWx3 uint8 in RGB order (grayscale images are replicated to 3 channels)."""
        return np.ascontiguousarray(self.load_bgr()[:, :, ::-1])

    def load_bgr(self) -> np.ndarray:
        """HxWx3 uint8 in OpenCV's BGR order, as decoded (saves the full-image channel flip of
        :meth:`load_rgb` when only a crop is needed)."""
        import cv2

        if self.rgb_path is None:
            raise FileNotFoundError(f"scene {self.scene_id} image {self.im_id}: no rgb/ or gray/ image")
        img = cv2.imread(str(self.rgb_path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise OSError(f"cannot read image {self.rgb_path}")
        if img.dtype == np.uint16:  # some datasets store 16-bit colour; keep the 8 high bits
            img = (img >> 8).astype(np.uint8)
        if img.ndim == 2:
            return np.repeat(img[:, :, None], 3, axis=2)
        if img.shape[2] == 4:
            img = img[:, :, :3]
        return img

    def load_depth(self) -> np.ndarray:
        """HxW float32 depth in mm (0 = invalid)."""
        import cv2

        if self.depth_path is None:
            raise FileNotFoundError(f"scene {self.scene_id} image {self.im_id}: no depth image")
        d = cv2.imread(str(self.depth_path), cv2.IMREAD_ANYDEPTH)
        if d is None:
            raise OSError(f"cannot read depth {self.depth_path}")
        return d.astype(np.float32) * np.float32(self.depth_scale)

    def visible(self, filt: VisibilityFilter | None = None) -> list[GtInstance]:
        """The instances that ``filt`` accepts (all of them when ``filt`` is None)."""
        if filt is None:
            return list(self.instances)
        return [inst for inst in self.instances if filt.accepts(inst)]


@dataclass(frozen=True)
class TestTarget:
    """One row of ``test_targets_bop19.json``: estimate ``inst_count`` poses of ``obj_id`` there."""

    scene_id: int
    im_id: int
    obj_id: int
    inst_count: int


@dataclass(frozen=True)
class ModelInfo:
    """One ``models_info.json`` entry. Sizes in mm; ``symmetries_discrete`` as [S,4,4] float64
    (row-major 4x4 from the file, translation part in mm); ``symmetries_continuous`` as a list of
    ``{"axis": [3], "offset": [3]}``. ``raw`` keeps the original dict (what ObjectSet.from_meshes takes)."""

    obj_id: int
    diameter: float
    bbox_min: np.ndarray  # [3]
    bbox_size: np.ndarray  # [3]
    symmetries_discrete: np.ndarray  # [S,4,4]
    symmetries_continuous: tuple[dict, ...] = ()
    raw: dict = field(default_factory=dict, repr=False)

    @property
    def is_symmetric(self) -> bool:
        return len(self.symmetries_discrete) > 0 or len(self.symmetries_continuous) > 0


# ----------------------------------------------------------------------------------------- helpers
def _read_json(path: Path):
    with open(path, encoding="utf-8") as f:
        return json.load(f)


def _read_mask(path: Path | None, kind: str) -> np.ndarray:
    import cv2

    if path is None:
        raise FileNotFoundError(f"this dataset has no {kind}/ images for the instance")
    m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if m is None:
        raise OSError(f"cannot read mask {path}")
    return m > 127


def _box(v) -> tuple[int, int, int, int] | None:
    if v is None:
        return None
    return tuple(int(round(float(x))) for x in v)  # type: ignore[return-value]


def _list_stems(folder: Path) -> dict[str, Path]:
    """``{stem: path}`` for the image files in ``folder`` (empty when missing); png wins over jpg."""
    try:
        names = os.listdir(folder)
    except (FileNotFoundError, NotADirectoryError):
        return {}
    def rank(name: str) -> int:
        ext = os.path.splitext(name)[1].lower()
        return _IMAGE_EXTS.index(ext) if ext in _IMAGE_EXTS else len(_IMAGE_EXTS)

    out: dict[str, Path] = {}
    for name in sorted(names, key=rank):
        stem, ext = os.path.splitext(name)
        if ext.lower() in _IMAGE_EXTS and stem not in out:
            out[stem] = folder / name
    return out


def _is_scene_dir(p: Path) -> bool:
    return p.is_dir() and bool(_SCENE_RE.match(p.name)) and (
        (p / "scene_camera.json").is_file() or (p / "scene_gt.json").is_file()
    )


def read_test_targets(path: str | os.PathLike) -> list[TestTarget]:
    """Rows of a ``test_targets_bop19.json`` file, sorted by (scene_id, im_id, obj_id)."""
    rows = [
        TestTarget(int(r["scene_id"]), int(r["im_id"]), int(r["obj_id"]), int(r.get("inst_count", 1)))
        for r in _read_json(Path(path))
    ]
    return sorted(rows, key=lambda r: (r.scene_id, r.im_id, r.obj_id))


def read_models_info(path: str | os.PathLike) -> dict[int, ModelInfo]:
    """Parse ``models_info.json`` (a file, or a folder that holds one) -> ``{obj_id: ModelInfo}``."""
    path = Path(path)
    if path.is_dir():
        path = path / "models_info.json"
    out: dict[int, ModelInfo] = {}
    for key, entry in _read_json(path).items():
        obj_id = int(key)
        sym_d = np.asarray(entry.get("symmetries_discrete", []), dtype=np.float64).reshape(-1, 4, 4)
        sym_c = tuple(
            {"axis": [float(a) for a in s["axis"]], "offset": [float(o) for o in s.get("offset", [0, 0, 0])]}
            for s in entry.get("symmetries_continuous", [])
        )
        out[obj_id] = ModelInfo(
            obj_id=obj_id,
            diameter=float(entry["diameter"]),
            bbox_min=np.array([entry["min_x"], entry["min_y"], entry["min_z"]], dtype=np.float64),
            bbox_size=np.array([entry["size_x"], entry["size_y"], entry["size_z"]], dtype=np.float64),
            symmetries_discrete=sym_d,
            symmetries_continuous=sym_c,
            raw=dict(entry),
        )
    return dict(sorted(out.items()))


def find_models_dir(root: str | os.PathLike, explicit: str | os.PathLike | None = None) -> Path | None:
    """The folder holding ``models_info.json`` for a dataset whose split folder (or root) is ``root``.

    Tried in order: ``explicit`` (a folder, or a models_info.json file -> its folder), ``root`` itself,
    ``root/models``, ``root/../models``, ``root/../models_eval``; a folder that also holds
    ``obj_*.ply`` meshes wins over one with only ``models_info.json``. None when nothing is found.
    """
    if explicit is not None:
        p = Path(explicit)
        p = p.parent if p.is_file() else p
        if not (p / "models_info.json").is_file():
            raise FileNotFoundError(f"no models_info.json in {p}")
        return p
    root = Path(root)
    found = [c for c in (root, root / "models", root.parent / "models", root.parent / "models_eval")
             if (c / "models_info.json").is_file()]
    with_meshes = [c for c in found if any(c.glob("obj_*.ply"))]
    return (with_meshes or found or [None])[0]


# ----------------------------------------------------------------------------------------- dataset
class BopDataset:
    """All scenes of one BOP split folder.

    ``BopDataset(root, split_dir=None)``: with ``split_dir`` the scenes are in ``root/split_dir``;
    without it ``root`` must itself be the split folder (e.g. ``/work/shared/lmo/real-dev``). A scene
    without ``scene_gt.json`` (a test split without GT) yields images with ``has_gt=False``.
    """

    def __init__(self, root: str | os.PathLike, split_dir: str | None = None) -> None:
        root = Path(root)
        self.split_root = root / split_dir if split_dir else root
        if not self.split_root.is_dir():
            raise FileNotFoundError(f"BOP split folder not found: {self.split_root}")
        scenes = sorted(p for p in self.split_root.iterdir() if _is_scene_dir(p))
        if not scenes:
            subs = sorted(p.name for p in self.split_root.iterdir()
                          if p.is_dir() and any(_is_scene_dir(q) for q in p.iterdir()))
            hint = f" (split folders here: {', '.join(subs)}; pass split_dir=)" if subs else ""
            raise FileNotFoundError(f"no BOP scene folders (NNNNNN/scene_camera.json) in {self.split_root}{hint}")
        self.scene_ids: list[int] = [int(p.name) for p in scenes]
        self._images: list[BopImage] = []
        for p in scenes:
            self._images.extend(self._read_scene(p))
        self._index = {im.key: i for i, im in enumerate(self._images)}

    # -- reading
    @staticmethod
    def _read_scene(scene_dir: Path) -> list[BopImage]:
        scene_id = int(scene_dir.name)
        cams = _read_json(scene_dir / "scene_camera.json") if (scene_dir / "scene_camera.json").is_file() else {}
        gt_path, info_path = scene_dir / "scene_gt.json", scene_dir / "scene_gt_info.json"
        gts = _read_json(gt_path) if gt_path.is_file() else None
        infos = _read_json(info_path) if info_path.is_file() else {}
        rgb = {}
        for d in _RGB_DIRS:
            rgb = _list_stems(scene_dir / d)
            if rgb:
                break
        depth = _list_stems(scene_dir / "depth")
        masks = _list_stems(scene_dir / "mask")
        masks_v = _list_stems(scene_dir / "mask_visib")

        keys = set(cams) | set(gts or {})
        images: list[BopImage] = []
        for im_id in sorted(int(k) for k in keys):
            k = str(im_id)
            cam = cams.get(k)
            if cam is None or "cam_K" not in cam:
                raise ValueError(f"{scene_dir}/scene_camera.json: image {im_id} has no cam_K")
            K = np.asarray(cam["cam_K"], dtype=np.float64).reshape(3, 3)
            stem = f"{im_id:06d}"
            insts = []
            info_list = infos.get(k, [])
            for gt_id, g in enumerate((gts or {}).get(k, [])):
                inf = info_list[gt_id] if gt_id < len(info_list) else {}
                mstem = f"{stem}_{gt_id:06d}"
                insts.append(GtInstance(
                    gt_id=gt_id,
                    obj_id=int(g["obj_id"]),
                    R=np.asarray(g["cam_R_m2c"], dtype=np.float64).reshape(3, 3),
                    t=np.asarray(g["cam_t_m2c"], dtype=np.float64).reshape(3),
                    bbox_obj=_box(inf.get("bbox_obj")),
                    bbox_visib=_box(inf.get("bbox_visib")),
                    px_count_all=_opt_int(inf.get("px_count_all")),
                    px_count_valid=_opt_int(inf.get("px_count_valid")),
                    px_count_visib=_opt_int(inf.get("px_count_visib")),
                    visib_fract=None if inf.get("visib_fract") is None else float(inf["visib_fract"]),
                    mask_path=masks.get(mstem),
                    mask_visib_path=masks_v.get(mstem),
                ))
            images.append(BopImage(
                scene_id=scene_id,
                im_id=im_id,
                rgb_path=rgb.get(stem),
                depth_path=depth.get(stem),
                K=K,
                depth_scale=float(cam.get("depth_scale", 1.0)),
                instances=tuple(insts),
                has_gt=gts is not None,
            ))
        return images

    # -- access
    def __len__(self) -> int:
        return len(self._images)

    def __iter__(self) -> Iterator[BopImage]:
        return iter(self._images)

    def __getitem__(self, i: int) -> BopImage:
        return self._images[i]

    def __repr__(self) -> str:
        return f"BopDataset({str(self.split_root)!r}, scenes={len(self.scene_ids)}, images={len(self)})"

    @property
    def dataset_root(self) -> Path:
        """The folder above the split folder (where BOP keeps models/ and the test targets)."""
        return self.split_root.parent

    def images(self, scene_id: int | None = None) -> list[BopImage]:
        """Images sorted by (scene_id, im_id), optionally of one scene."""
        if scene_id is None:
            return list(self._images)
        return [im for im in self._images if im.scene_id == scene_id]

    def image(self, scene_id: int, im_id: int) -> BopImage:
        try:
            return self._images[self._index[(int(scene_id), int(im_id))]]
        except KeyError:
            raise KeyError(f"no image {im_id} in scene {scene_id} of {self.split_root}") from None

    def instances(self, filt: VisibilityFilter | None = None) -> list[tuple[BopImage, GtInstance]]:
        """Every (image, instance) pair that ``filt`` accepts, in image order then gt_id order."""
        return [(im, inst) for im in self._images for inst in im.visible(filt)]

    def obj_ids(self) -> list[int]:
        """Sorted ids of the objects that occur in the GT."""
        return sorted({inst.obj_id for im in self._images for inst in im.instances})

    # -- side files
    def test_targets_path(self) -> Path | None:
        for cand in (self.split_root / "test_targets_bop19.json", self.dataset_root / "test_targets_bop19.json"):
            if cand.is_file():
                return cand
        return None

    def test_targets(self, path: str | os.PathLike | None = None) -> list[TestTarget]:
        """``test_targets_bop19.json`` from ``path``, the split folder or the dataset root."""
        p = Path(path) if path is not None else self.test_targets_path()
        if p is None:
            raise FileNotFoundError(f"no test_targets_bop19.json in {self.split_root} or {self.dataset_root}")
        return read_test_targets(p)

    def target_images(self, targets: Sequence[TestTarget] | None = None) -> list[BopImage]:
        """The images named by the test targets (default: this dataset's file), sorted."""
        keys = {(t.scene_id, t.im_id) for t in (targets if targets is not None else self.test_targets())}
        missing = keys - set(self._index)
        if missing:
            raise KeyError(f"test targets name images not in the dataset: {sorted(missing)[:5]}")
        return [im for im in self._images if im.key in keys]

    def models_dir(self, path: str | os.PathLike | None = None) -> Path | None:
        return find_models_dir(self.split_root, path)

    def models_info(self, path: str | os.PathLike | None = None) -> dict[int, ModelInfo]:
        """models_info.json from ``path`` or the usual places (see :func:`find_models_dir`)."""
        d = self.models_dir(path)
        if d is None:
            raise FileNotFoundError(
                f"no models_info.json in {self.split_root}, its models/, ../models or ../models_eval")
        return read_models_info(d)


def _opt_int(v) -> int | None:
    return None if v is None else int(v)

