"""``crt6d synth``: render a synthetic dataset in the BOP format (CPU, headless, deterministic).

    crt6d synth --out /work/data/synth --scenes 50 --images-per-scene 20 --seed 0          # procedural set
    crt6d synth --models ../shared/lmo/models --out /tmp/lmo_synth --scenes 2 --images-per-scene 4 --seed 1

Output (BOP-scenewise, the scenes directly under ``--out``)::

    OUT/models/obj_XXXXXX.ply + models_info.json     (copied, or the procedural set written)
    OUT/models_info.json   OUT/camera.json   OUT/test_targets_bop19.json   OUT/synth_config.json
    OUT/NNNNNN/rgb/IMID.png  depth/IMID.png (uint16, x depth_scale = mm)  mask/IMID_GTID.png
             mask_visib/IMID_GTID.png  scene_gt.json  scene_gt_info.json  scene_camera.json

A scene is one physics drop: a random subset of the target objects plus random distractor
primitives fall onto a textured table (pybullet), with textured walls around and a procedural
background behind. Each image of the scene is a new camera (distance, elevation 0-89 deg, any
azimuth, look-at the target cluster with a small offset, in-plane roll), new lights (ambient + 1-4
directional, warm/cool tints, specular) and a new sensor response (see ``synth_sensor``).

Labels come from the renderer, not from estimates: ``mask`` = the instance rendered alone (its
truncated part counted in ``px_count_all`` / ``bbox_obj`` as BOP's calc_gt_info does), ``mask_visib``
= pixels where the instance wins the depth test of the full scene (exact; BOP estimates it from depth
with a 15 mm tolerance), depth = camera z of the visible surface.

Determinism: scene content is drawn from ``SeedSequence([seed, scene_id])`` and each image from
``SeedSequence([seed, scene_id, im_id])``; the number of workers does not change any file.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import re
import shutil
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from crt6d.model.data.mesh import Mesh, read_ply
from crt6d.model.data.physics import drop_objects
from crt6d.model.data.procedural import procedural_objects, write_procedural_models
from crt6d.model.data.render import DrawItem, Lighting, Renderer
from crt6d.model.data.synth_sensor import SensorParams, apply_sensor
from crt6d.model.data.synth_textures import marker_board, random_distractor, random_texture

__all__ = ["Camera", "SynthConfig", "load_objects", "generate", "render_scene", "main"]

# LM-O / Kinect-like intrinsics at 640x480 (BOP lmo camera.json)
_LMO_K = (572.4114, 0.0, 325.2611, 0.0, 573.57043, 242.04899, 0.0, 0.0, 1.0)
_WARM = np.array([1.0, 0.82, 0.62])
_COOL = np.array([0.78, 0.88, 1.0])


@dataclasses.dataclass(frozen=True)
class Camera:
    """Pinhole camera: image size and row-major K (OpenCV, pixel centres at integer coordinates)."""

    width: int = 640
    height: int = 480
    K: tuple[float, ...] = _LMO_K

    @property
    def matrix(self) -> np.ndarray:
        return np.asarray(self.K, np.float64).reshape(3, 3)

    @classmethod
    def from_json(cls, path: str | os.PathLike) -> Camera:
        """BOP ``camera.json`` (fx, fy, cx, cy, width, height) or a file with ``cam_K``."""
        d = json.loads(Path(path).read_text())
        if "cam_K" in d:
            K = tuple(float(x) for x in d["cam_K"])
        else:
            K = (float(d["fx"]), 0.0, float(d["cx"]), 0.0, float(d["fy"]), float(d["cy"]), 0.0, 0.0, 1.0)
        return cls(int(d["width"]), int(d["height"]), K)

    def resized(self, width: int, height: int) -> Camera:
        """Same field of view at another resolution (pixel-centre convention kept)."""
        if (width, height) == (self.width, self.height):
            return self
        sx, sy = width / self.width, height / self.height
        K = self.matrix.copy()
        K[0, 0] *= sx
        K[0, 1] *= sx
        K[1, 1] *= sy
        K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
        K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
        return Camera(int(width), int(height), tuple(float(x) for x in K.ravel()))


@dataclasses.dataclass(frozen=True)
class SynthConfig:
    """Everything that determines the generated files (written to ``synth_config.json``)."""

    out: str
    models: str = "procedural"
    scenes: int = 10
    images_per_scene: int = 20
    seed: int = 0
    scene_offset: int = 0
    camera: Camera = Camera()
    depth_scale: float = 0.1
    ssaa: int = 1
    rgb_ext: str = "png"
    distance_range: tuple[float, float] = (346.0, 1500.0)
    elevation_range: tuple[float, float] = (0.0, 89.0)
    targets_range: tuple[int, int] | None = None  # default: (min(3, N), min(N, 10))
    distractors_range: tuple[int, int] = (4, 14)
    min_visib_target: float = 0.1  # test_targets_bop19.json lists instances at least this visible

    def __post_init__(self) -> None:
        if self.scenes < 1 or self.images_per_scene < 1:
            raise ValueError("scenes and images_per_scene must be >= 1")
        if self.rgb_ext not in ("png", "jpg"):
            raise ValueError("rgb_ext must be 'png' or 'jpg'")
        if self.depth_scale <= 0:
            raise ValueError("depth_scale must be > 0")


# ----------------------------------------------------------------------------------------------
# objects


def load_objects(models: str | os.PathLike | None) -> tuple[dict[int, Mesh], dict[int, dict]]:
    """``procedural``/None -> the built-in set; else a BOP models folder (obj_XXXXXX.ply + models_info)."""
    if models is None or str(models) == "procedural":
        return procedural_objects()
    d = Path(models)
    info_path = d / "models_info.json"
    if not info_path.is_file():
        raise FileNotFoundError(f"no models_info.json in {d}")
    infos = {int(k): v for k, v in json.loads(info_path.read_text()).items()}
    meshes = {}
    for p in sorted(d.glob("obj_*.ply")):
        m = re.fullmatch(r"obj_(\d+)\.ply", p.name)
        if m:
            meshes[int(m.group(1))] = read_ply(p)
    if not meshes:
        raise FileNotFoundError(f"no obj_XXXXXX.ply models in {d}")
    return meshes, {k: infos[k] for k in meshes if k in infos}


def _write_models(cfg: SynthConfig, out: Path) -> None:
    mdir = out / "models"
    if cfg.models == "procedural":
        write_procedural_models(mdir)
    else:
        mdir.mkdir(parents=True, exist_ok=True)
        src = Path(cfg.models)
        for p in sorted(src.glob("obj_*.ply")) + [src / "models_info.json"]:
            shutil.copyfile(p, mdir / p.name)
    shutil.copyfile(mdir / "models_info.json", out / "models_info.json")


# ----------------------------------------------------------------------------------------------
# geometry helpers


def _look_at(eye: np.ndarray, target: np.ndarray, roll: float) -> np.ndarray:
    """World->camera 4x4 (OpenCV axes) for a camera at ``eye`` looking at ``target``, world z up."""
    f = target - eye
    f /= np.linalg.norm(f)
    up = np.array([0.0, 0.0, 1.0])
    r = np.cross(f, up)
    if np.linalg.norm(r) < 1e-6:
        r = np.array([1.0, 0.0, 0.0])
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    R = np.stack([r, d, f])
    c, s = math.cos(roll), math.sin(roll)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ R
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ eye
    return T


def _plane(size_u: float, size_v: float, period: float, rng: np.random.Generator) -> tuple[Mesh, np.ndarray]:
    """A quad in its local xy plane (normal +z) centred at 0 with texture coordinates (mm / period)."""
    hu, hv = size_u / 2, size_v / 2
    v = np.array([[-hu, -hv, 0], [hu, -hv, 0], [hu, hv, 0], [-hu, hv, 0]], np.float32)
    f = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    n = np.tile(np.array([0, 0, 1], np.float32), (4, 1))
    off = rng.uniform(0, 1, 2)
    th = rng.uniform(0, 2 * np.pi)
    rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    uv = (v[:, :2] @ rot.T) / period + off
    return Mesh(v, f, np.full((4, 3), 255, np.uint8), n), uv.astype(np.float32)


def _material(rng: np.random.Generator, spec_max: float) -> dict:
    gain = rng.uniform(0.88, 1.12, 3) * rng.uniform(0.8, 1.2)
    return {"gain": tuple(float(x) for x in gain), "specular": float(rng.uniform(0, spec_max)),
            "shininess": float(2 ** rng.uniform(2, 7))}


def _bbox(mask: np.ndarray) -> list[int]:
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    x0, y0 = int(xs.min()), int(ys.min())
    return [x0, y0, int(xs.max()) - x0 + 1, int(ys.max()) - y0 + 1]


def _lighting(rng: np.random.Generator, T_w2c: np.ndarray, centre: np.ndarray, radius: float) -> Lighting:
    R_w2c = T_w2c[:3, :3]
    n = int(rng.integers(1, 5))
    temp = rng.uniform(0, 1)
    dirs, cols = [], []
    total = rng.uniform(0.55, 1.35)
    weights = np.sort(rng.dirichlet(np.ones(n) * 0.8))[::-1]  # light 0 (shadows) is the strongest
    for i in range(n):
        if i == n - 1 and n > 1 and rng.random() < 0.3:
            d_c = np.array([rng.normal(0, 0.2), rng.normal(0, 0.2), -1.0])  # light at the camera
        else:
            az, el = rng.uniform(0, 2 * np.pi), math.radians(rng.uniform(15, 90))
            d_c = R_w2c @ np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        t = np.clip(temp + rng.normal(0, 0.15), 0, 1)
        dirs.append(tuple(float(x) for x in d_c / np.linalg.norm(d_c)))
        cols.append(tuple(float(x) for x in (_WARM * (1 - t) + _COOL * t) * total * weights[i]))
    t_a = np.clip(temp + rng.normal(0, 0.2), 0, 1)
    amb = (_WARM * (1 - t_a) + _COOL * t_a) * rng.uniform(0.08, 0.45)
    shadow_c = T_w2c[:3, :3] @ centre + T_w2c[:3, 3]
    return Lighting(tuple(float(x) for x in amb), dirs, cols, shadow_centre=tuple(float(x) for x in shadow_c),
                    shadow_radius=radius, shadow_strength=float(rng.uniform(0.5, 1.0)))


# ----------------------------------------------------------------------------------------------
# one scene (runs in a worker process)

_STATE: dict = {}


def _state(cfg: SynthConfig) -> tuple[Renderer, dict[int, Mesh]]:
    key = (cfg.models, cfg.camera.width, cfg.camera.height, cfg.ssaa)
    if _STATE.get("key") != key:
        if "renderer" in _STATE:
            _STATE["renderer"].release()
        meshes, _ = load_objects(cfg.models)
        ren = Renderer(cfg.camera.width, cfg.camera.height, ssaa=cfg.ssaa)
        for oid, m in meshes.items():
            ren.add_mesh(f"obj/{oid}", m)
        _STATE.clear()
        _STATE.update(key=key, renderer=ren, meshes=meshes)
    return _STATE["renderer"], _STATE["meshes"]


def _imwrite(path: Path, img: np.ndarray) -> None:
    ext = path.suffix.lower()
    params = [cv2.IMWRITE_PNG_COMPRESSION, 1] if ext == ".png" else [cv2.IMWRITE_JPEG_QUALITY, 95]
    if img.ndim == 3:
        img = img[..., ::-1]
    if not cv2.imwrite(str(path), np.ascontiguousarray(img), params):
        raise OSError(f"could not write {path}")


def _write_json_lines(path: Path, obj: dict | list) -> None:
    """JSON with one top-level entry per line (compact, diff-friendly, deterministic)."""
    if isinstance(obj, dict):
        body = ",\n".join(f" {json.dumps(str(k))}: {json.dumps(v)}" for k, v in obj.items())
        text = "{\n" + body + "\n}\n"
    else:
        text = "[\n" + ",\n".join(f" {json.dumps(v)}" for v in obj) + "\n]\n"
    path.write_text(text)


def render_scene(cfg: SynthConfig, scene_id: int) -> dict:
    """Generate scene ``scene_id`` into ``cfg.out``; -> {"scene_id", "targets": [(im_id, obj_id, n)]}."""
    ren, meshes = _state(cfg)
    K = cfg.camera.matrix
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, scene_id]))
    obj_ids = sorted(meshes)
    lo, hi = cfg.targets_range or (min(3, len(obj_ids)), min(len(obj_ids), 10))
    n_t = int(rng.integers(lo, hi + 1))
    targets = [int(x) for x in rng.choice(obj_ids, size=n_t, replace=False)]
    n_d = int(rng.integers(cfg.distractors_range[0], cfg.distractors_range[1] + 1))
    distractors = [random_distractor(rng) for _ in range(n_d)]
    for j, d in enumerate(distractors):
        ren.add_mesh(f"scene/d{j}", d)
    vsets = [meshes[o].vertices for o in targets] + [d.vertices for d in distractors]
    radii = [float(np.linalg.norm(v, axis=1).max()) for v in vsets]
    spread = rng.uniform(0.5, 1.0) * (40.0 + 35.0 * math.sqrt(len(vsets))) + 0.3 * float(np.median(radii))
    poses_w = drop_objects(vsets, rng, spread=spread)
    t_pos = np.array([poses_w[i][:3, 3] + poses_w[i][:3, :3] @ (0.5 * (vsets[i].min(0) + vsets[i].max(0)))
                      for i in range(len(targets))])
    centre = t_pos.mean(axis=0)

    # static props: table, optional marker board, walls, far background
    static: list[DrawItem] = []
    walls: dict[int, tuple[np.ndarray, float]] = {}  # static index -> (inward normal, distance)
    size = rng.uniform(1200, 2600)
    table, uv = _plane(size, size, rng.uniform(120, 900), rng)
    tex = marker_board(rng, 512) if rng.random() < 0.2 else random_texture(rng, 512)
    ren.add_mesh("scene/table", table, uv)
    ren.add_texture("scene/table", tex)
    T = np.eye(4)
    T[:2, 3] = centre[:2] + rng.normal(0, 150, 2)
    static.append(DrawItem("scene/table", T, 0, texture="scene/table", two_sided=True, casts_shadow=False,
                           **_material(rng, 0.3)))
    if rng.random() < 0.4:
        side = rng.uniform(300, 600)
        board, uv = _plane(side, side, side, rng)
        ren.add_mesh("scene/board", board, uv)
        ren.add_texture("scene/board", marker_board(rng, 512))
        T = np.eye(4)
        T[:3, :3] = _rz(rng.uniform(0, 2 * np.pi))
        T[:3, 3] = [centre[0] + rng.normal(0, 50), centre[1] + rng.normal(0, 50), 0.5]
        static.append(DrawItem("scene/board", T, 0, texture="scene/board", two_sided=True, casts_shadow=False,
                               **_material(rng, 0.2)))
    for w in range(int(rng.integers(0, 4))):
        wall, uv = _plane(rng.uniform(1500, 4000), rng.uniform(1200, 3000), rng.uniform(150, 1500), rng)
        ren.add_mesh(f"scene/w{w}", wall, uv)
        ren.add_texture(f"scene/w{w}", random_texture(rng, 256))
        az, dist = rng.uniform(0, 2 * np.pi), rng.uniform(500, 2200)
        n_in = -np.array([math.cos(az), math.sin(az), 0.0])  # wall normal points to the cluster
        Rw = np.stack([np.cross([0, 0, 1.0], n_in), [0, 0, 1.0], n_in], axis=1)
        T = np.eye(4)
        T[:3, :3] = Rw
        T[:3, 3] = centre - n_in * dist
        T[2, 3] = 600.0
        static.append(DrawItem(f"scene/w{w}", T, 0, texture=f"scene/w{w}", two_sided=True, casts_shadow=False,
                               **_material(rng, 0.3)))
        walls[len(static) - 1] = (n_in, dist)
    ren.add_texture("scene/bg", random_texture(rng, 256))
    t_mats = [_material(rng, 0.5) for _ in targets]
    d_mats = [_material(rng, 0.8) for _ in distractors]
    bounds = [(poses_w[i][:3, 3] + poses_w[i][:3, :3] @ (0.5 * (v.min(0) + v.max(0))),
               0.5 * float(np.linalg.norm(v.max(0) - v.min(0)))) for i, v in enumerate(vsets)]

    shadow_radius = max(float(np.linalg.norm(c - centre)) + r for c, r in bounds) + 20.0
    sdir = Path(cfg.out) / f"{scene_id:06d}"
    for sub in ("rgb", "depth", "mask", "mask_visib"):
        (sdir / sub).mkdir(parents=True, exist_ok=True)
    scene_gt, scene_info, scene_cam, target_rows = {}, {}, {}, []
    for im_id in range(cfg.images_per_scene):
        irng = np.random.default_rng(np.random.SeedSequence([cfg.seed, scene_id, im_id]))
        T_w2c = _sample_camera(irng, cfg, centre, bounds)
        items = [DrawItem(f"obj/{o}", T_w2c @ poses_w[i], i + 1, **t_mats[i]) for i, o in enumerate(targets)]
        items += [DrawItem(f"scene/d{j}", T_w2c @ poses_w[len(targets) + j], 0, **d_mats[j])
                  for j in range(n_d)]
        eye = -T_w2c[:3, :3].T @ T_w2c[:3, 3]
        for k, s in enumerate(static):
            if k in walls and float(np.dot(eye - centre, -walls[k][0])) > walls[k][1] - 50.0:
                continue  # the camera stands behind this wall: leave it out of this view
            items.append(dataclasses.replace(s, pose=T_w2c @ s.pose))
        light = _lighting(irng, T_w2c, centre, shadow_radius)
        bg_gain = tuple(float(x) for x in irng.uniform(0.4, 1.1) * irng.uniform(0.9, 1.1, 3))
        out = ren.render(items, K, light, background="scene/bg", background_gain=bg_gain)
        rgb = apply_sensor(out.rgb, SensorParams.sample(irng), irng)
        depth_q = np.round(out.depth / cfg.depth_scale)
        depth_png = np.where((out.depth > 0) & (depth_q <= 65535), depth_q, 0).astype(np.uint16)
        masks = ren.render_masks(items[:len(targets)], K)
        name = f"{im_id:06d}"
        _imwrite(sdir / "rgb" / f"{name}.{cfg.rgb_ext}", rgb)
        _imwrite(sdir / "depth" / f"{name}.png", depth_png)
        gts, infos = [], []
        counts: dict[int, int] = {}
        for g, (o, it, mo) in enumerate(zip(targets, items, masks)):
            visib = mo.mask & (out.inst == g + 1)
            _imwrite(sdir / "mask" / f"{name}_{g:06d}.png", mo.mask.astype(np.uint8) * 255)
            _imwrite(sdir / "mask_visib" / f"{name}_{g:06d}.png", visib.astype(np.uint8) * 255)
            n_vis = int(visib.sum())
            fract = n_vis / mo.px_count_all if mo.px_count_all > 0 else 0.0
            gts.append({"cam_R_m2c": [float(x) for x in it.pose[:3, :3].ravel()],
                        "cam_t_m2c": [float(x) for x in it.pose[:3, 3]], "obj_id": o})
            infos.append({"bbox_obj": mo.bbox_obj if n_vis > 0 else [-1, -1, -1, -1],
                          "bbox_visib": _bbox(visib), "px_count_all": mo.px_count_all,
                          "px_count_valid": int((depth_png[mo.mask] > 0).sum()), "px_count_visib": n_vis,
                          "visib_fract": float(fract)})
            if fract >= cfg.min_visib_target:
                counts[o] = counts.get(o, 0) + 1
        scene_gt[str(im_id)] = gts
        scene_info[str(im_id)] = infos
        scene_cam[str(im_id)] = {"cam_K": [float(x) for x in K.ravel()], "depth_scale": cfg.depth_scale,
                                 "cam_R_w2c": [float(x) for x in T_w2c[:3, :3].ravel()],
                                 "cam_t_w2c": [float(x) for x in T_w2c[:3, 3]]}
        target_rows += [(im_id, o, n) for o, n in sorted(counts.items())]
    for fname, obj in (("scene_gt.json", scene_gt), ("scene_gt_info.json", scene_info),
                       ("scene_camera.json", scene_cam)):
        _write_json_lines(sdir / fname, obj)
    ren.clear_resources("scene/")
    return {"scene_id": scene_id, "targets": target_rows}


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _sample_camera(rng: np.random.Generator, cfg: SynthConfig, centre: np.ndarray, bounds) -> np.ndarray:
    """World->camera pose: distance/elevation/azimuth around the cluster, small look-at offset, roll.
    Retries (up to 30) when the camera would sit inside or right next to an object."""
    for _ in range(30):
        d = rng.uniform(*cfg.distance_range)
        el = math.radians(rng.uniform(*cfg.elevation_range))
        az = rng.uniform(0, 2 * np.pi)
        look = centre + rng.normal(0, 25.0, 3)
        look[2] = max(look[2], 0.0)
        eye = look + d * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        roll = math.radians(rng.normal(0, 7.0))
        if eye[2] < 15.0:
            continue
        if all(np.linalg.norm(eye - c) > r + 40.0 for c, r in bounds):
            break
    return _look_at(eye, look, roll)


# ----------------------------------------------------------------------------------------------
# driver


def _run(args: tuple[SynthConfig, int]) -> dict:
    return render_scene(*args)


def generate(cfg: SynthConfig, workers: int = 2, progress: bool = True) -> dict:
    """Render all scenes of ``cfg`` (``workers`` processes over scenes) and write the dataset files."""
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    _write_models(cfg, out)
    cam = cfg.camera
    K = cam.matrix
    (out / "camera.json").write_text(json.dumps({
        "cx": K[0, 2], "cy": K[1, 2], "depth_scale": cfg.depth_scale, "fx": K[0, 0], "fy": K[1, 1],
        "height": cam.height, "width": cam.width}, indent=1))
    cfg_dict = dataclasses.asdict(cfg)
    (out / "synth_config.json").write_text(json.dumps(cfg_dict, indent=1))
    scene_ids = list(range(cfg.scene_offset, cfg.scene_offset + cfg.scenes))
    total = len(scene_ids) * cfg.images_per_scene
    from tqdm import tqdm

    bar = tqdm(total=total, unit="img", desc="synth", disable=not progress, file=sys.stderr)
    results = []
    t0 = time.perf_counter()
    if workers <= 1:
        for sid in scene_ids:
            results.append(render_scene(cfg, sid))
            bar.update(cfg.images_per_scene)
    else:
        import multiprocessing as mp

        n_proc = min(workers, len(scene_ids))
        # llvmpipe starts one raster thread per core in every process; split the cores instead
        lp_threads = os.environ.get("LP_NUM_THREADS")
        if lp_threads is None:
            os.environ["LP_NUM_THREADS"] = str(max(1, (os.cpu_count() or 1) // n_proc))
        try:
            pool = mp.get_context("spawn").Pool(n_proc)
        finally:
            if lp_threads is None:
                os.environ.pop("LP_NUM_THREADS", None)
        with pool:
            for res in pool.imap_unordered(_run, [(cfg, s) for s in scene_ids]):
                results.append(res)
                bar.update(cfg.images_per_scene)
    bar.close()
    elapsed = time.perf_counter() - t0
    rows = []
    for res in sorted(results, key=lambda r: r["scene_id"]):
        rows += [{"im_id": im, "inst_count": n, "obj_id": o, "scene_id": res["scene_id"]}
                 for im, o, n in res["targets"]]
    tt = out / "test_targets_bop19.json"
    if cfg.scene_offset and tt.is_file():  # extending an existing dataset
        old = [r for r in json.loads(tt.read_text()) if r["scene_id"] not in set(scene_ids)]
        rows = sorted(old + rows, key=lambda r: (r["scene_id"], r["im_id"], r["obj_id"]))
    _write_json_lines(tt, rows)
    return {"images": total, "seconds": elapsed, "images_per_second": total / max(elapsed, 1e-9)}


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="crt6d synth", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models", default="procedural",
                   help="BOP models folder (obj_XXXXXX.ply + models_info.json) or 'procedural' (default)")
    p.add_argument("--out", required=True, help="output dataset folder (scenes are written directly in it)")
    p.add_argument("--scenes", type=int, default=10)
    p.add_argument("--images-per-scene", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--scene-offset", type=int, default=0, help="first scene id (to extend a dataset)")
    p.add_argument("--camera", help="BOP camera.json (default: LM-O intrinsics)")
    p.add_argument("--width", type=int, help="image width (default: the camera's, 640)")
    p.add_argument("--height", type=int, help="image height (default: the camera's, 480)")
    p.add_argument("--workers", type=int, default=2, help="processes, one scene at a time each (default 2)")
    p.add_argument("--depth-scale", type=float, default=0.1, help="mm per depth PNG unit (default 0.1)")
    p.add_argument("--ssaa", type=int, default=1, help="odd RGB supersampling factor (1 = off, 3 = 9x cost)")
    p.add_argument("--rgb-format", choices=("png", "jpg"), default="png")
    p.add_argument("--no-progress", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    cam = Camera.from_json(args.camera) if args.camera else Camera()
    if args.width or args.height:
        w = args.width or round(cam.width * args.height / cam.height)
        h = args.height or round(cam.height * args.width / cam.width)
        cam = cam.resized(w, h)
    models = args.models if args.models == "procedural" else str(Path(args.models).resolve())
    try:
        cfg = SynthConfig(out=str(Path(args.out).resolve()), models=models, scenes=args.scenes,
                          images_per_scene=args.images_per_scene, seed=args.seed, scene_offset=args.scene_offset,
                          camera=cam, depth_scale=args.depth_scale, ssaa=args.ssaa, rgb_ext=args.rgb_format)
        if cfg.models != "procedural":
            load_objects(cfg.models)  # fail early, in the parent
    except (ValueError, FileNotFoundError) as e:
        print(f"crt6d synth: {e}", file=sys.stderr)
        return 2
    stats = generate(cfg, workers=args.workers, progress=not args.no_progress)
    print(f"wrote {stats['images']} images to {cfg.out} in {stats['seconds']:.1f} s "
          f"({stats['images_per_second']:.2f} images/s, {args.workers} worker(s))")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
