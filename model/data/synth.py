"""``crt6d synth``: render a synthetic dataset in the BOP format (CPU, headless, deterministic).

    crt6d synth --out /work/data/synth --scenes 50 --images-per-scene 20 --seed 0          # procedural set
    crt6d synth --models ../shared/lmo/models --out /tmp/lmo_synth --scenes 2 --images-per-scene 4 --seed 1
    crt6d synth --models ../shared/lmo/models --out /tmp/lmo_photo --backgrounds /work/backgrounds   # real photos

Output (BOP-scenewise, the scenes directly under ``--out``)::

    OUT/models/obj_XXXXXX.ply + models_info.json     (copied, or the procedural set written)
    OUT/models_info.json   OUT/camera.json   OUT/test_targets_bop19.json   OUT/synth_config.json
    OUT/NNNNNN/rgb/IMID.png  depth/IMID.png (uint16, x depth_scale = mm)  mask/IMID_GTID.png
             mask_visib/IMID_GTID.png  scene_gt.json  scene_gt_info.json  scene_camera.json

A scene is one physics drop: a random subset of the target objects plus random distractor
primitives fall onto a textured table (pybullet), with textured walls around and a background image
behind. With ``--backgrounds DIR`` (photographs, e.g. from ``scripts/collect_backgrounds.sh``) each of
these textures (background, table, walls, distractor colours) is a random crop of a photo with
probability ``--photo-fraction`` (default 0.5) and procedural otherwise; without it all are procedural.
A target starts its fall standing upright (model +z up, random yaw) with probability ``--upright-fraction``
(default 0.5; BOP models such as LM-O's are scanned standing on their base), else at a random
orientation. Each image of the scene is a new camera (distance, elevation 0-89 deg, any
azimuth, look-at the target cluster with a small offset, in-plane roll), new lights (ambient + 1-4
directional, warm/cool tints, specular) and a new sensor response (see ``synth_sensor``). Shading is
in linear light (8-bit colours linearised in the shader); the sensor model applies auto exposure and
the display gamma.

Labels come from the renderer, not from estimates: ``mask`` = the instance rendered alone (its
truncated part counted in ``px_count_all`` / ``bbox_obj`` as BOP's calc_gt_info does), ``mask_visib``
= pixels where the instance wins the depth test of the full scene (exact; BOP estimates it from depth
with a 15 mm tolerance), depth = camera z of the visible surface.

With ``--trajectory`` a scene is a video instead: one static scene, and its images are consecutive frames
of one smooth camera path around the cluster (``synth_scene.orbit_cameras``: ``--orbit-deg`` of azimuth
over the sequence, elevation and distance moving smoothly within ``--orbit-elevation`` and
``--orbit-distance``), with the lights fixed in the world and one sensor response for the whole sequence
(its noise is new in every frame). Ground truth is written as for any scene, so tracking can be
measured on it (``scripts/bench_tracking.py``)::

    crt6d synth --models ../shared/lmo/models --out data/track_seq --trajectory --scenes 1 \
                --images-per-scene 300 --targets 5 5 --seed 3

Without pybullet (it has no wheels for some Pythons), record the drops where it is installed and render
them elsewhere: ``crt6d synth ... --record-drops DIR`` writes each scene's resting poses (seconds a
scene, no images), ``crt6d synth ... --drops DIR`` (same models, seed, scenes and options) renders from
them; see ``drops``.

Determinism: scene content is drawn from ``SeedSequence([seed, scene_id])`` and each image from
``SeedSequence([seed, scene_id, im_id])``; the number of workers does not change any file.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import shutil
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from crt6d.model.data.drops import DropRecorded, NullRenderer, drop_path, recording_drop, replaying_drop
from crt6d.model.data.mesh import Mesh, read_ply
from crt6d.model.data.procedural import procedural_objects, write_procedural_models
from crt6d.model.data.render import Renderer
from crt6d.model.data.synth_scene import (
    Scene,
    build_scene,
    move_lighting,
    orbit_cameras,
    sample_camera,
    sample_lighting,
)
from crt6d.model.data.synth_sensor import SensorParams, apply_sensor
from crt6d.model.data.synth_textures import PhotoSource

__all__ = ["Camera", "SynthConfig", "load_objects", "generate", "record_drops", "render_scene", "main"]

# LM-O / Kinect-like intrinsics at 640x480 (BOP lmo camera.json)
_LMO_K = (572.4114, 0.0, 325.2611, 0.0, 573.57043, 242.04899, 0.0, 0.0, 1.0)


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
    backgrounds: str | None = None  # folder of photographs for backgrounds / textures (None: procedural)
    photo_fraction: float = 0.5     # share of textures that are photo crops when ``backgrounds`` is set
    upright_fraction: float = 0.5   # share of targets dropped standing upright (model +z up), the rest tumbling
    drops: str | None = None        # folder of recorded drops (``drops``) to replay instead of running pybullet
    trajectory: bool = False        # a scene's images are consecutive frames of one smooth camera path
    orbit_deg: float = 360.0        # trajectory: azimuth swept over the whole sequence, degrees
    orbit_elevation: tuple[float, float] = (20.0, 50.0)  # trajectory: elevation goes lo -> hi -> lo, degrees
    orbit_distance: tuple[float, float] = (600.0, 900.0)  # trajectory: distance to the cluster, mm

    def __post_init__(self) -> None:
        if self.scenes < 1 or self.images_per_scene < 1:
            raise ValueError("scenes and images_per_scene must be >= 1")
        if self.rgb_ext not in ("png", "jpg"):
            raise ValueError("rgb_ext must be 'png' or 'jpg'")
        if self.depth_scale <= 0:
            raise ValueError("depth_scale must be > 0")
        if not 0.0 <= self.photo_fraction <= 1.0:
            raise ValueError("photo_fraction must be in [0, 1]")
        if not 0.0 <= self.upright_fraction <= 1.0:
            raise ValueError("upright_fraction must be in [0, 1]")
        el, dist = self.orbit_elevation, self.orbit_distance
        if not (len(el) == 2 and 0.0 <= el[0] <= el[1] <= 89.0):
            raise ValueError(f"orbit_elevation must be lo <= hi within [0, 89] degrees, got {el}")
        if not (len(dist) == 2 and 200.0 <= dist[0] <= dist[1]):
            raise ValueError(f"orbit_distance must be lo <= hi, lo >= 200 mm (outside the cluster), got {dist}")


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


def _bbox(mask: np.ndarray) -> list[int]:
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    x0, y0 = int(xs.min()), int(ys.min())
    return [x0, y0, int(xs.max()) - x0 + 1, int(ys.max()) - y0 + 1]


# ----------------------------------------------------------------------------------------------
# one scene (runs in a worker process)

_STATE: dict = {}


def _photos(cfg: SynthConfig) -> PhotoSource | None:
    """The process's photo source for ``cfg.backgrounds`` (loaded once per folder)."""
    if "photos" not in _STATE or _STATE.get("photos_key") != cfg.backgrounds:
        _STATE["photos"] = PhotoSource(cfg.backgrounds) if cfg.backgrounds else None
        _STATE["photos_key"] = cfg.backgrounds
    return _STATE["photos"]


def _meshes(cfg: SynthConfig) -> dict[int, Mesh]:
    """The process's target meshes for ``cfg.models`` (loaded once per models folder)."""
    if _STATE.get("meshes_key") != cfg.models:
        _STATE["meshes"], _ = load_objects(cfg.models)
        _STATE["meshes_key"] = cfg.models
    return _STATE["meshes"]


def _state(cfg: SynthConfig) -> tuple[Renderer, dict[int, Mesh]]:
    meshes = _meshes(cfg)
    key = (cfg.models, cfg.camera.width, cfg.camera.height, cfg.ssaa)
    if _STATE.get("key") != key:
        if "renderer" in _STATE:
            _STATE["renderer"].release()
        ren = Renderer(cfg.camera.width, cfg.camera.height, ssaa=cfg.ssaa)
        for oid, m in meshes.items():
            ren.add_mesh(f"obj/{oid}", m)
        _STATE.update(key=key, renderer=ren)
    return _STATE["renderer"], meshes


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
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, scene_id]))
    kw = {"drop": replaying_drop(drop_path(cfg.drops, scene_id), scene_id)} if cfg.drops else {}
    scene = build_scene(rng, ren, meshes, cfg.targets_range, cfg.distractors_range, _photos(cfg),
                        cfg.photo_fraction, cfg.upright_fraction, **kw)
    sdir = Path(cfg.out) / f"{scene_id:06d}"
    for sub in ("rgb", "depth", "mask", "mask_visib"):
        (sdir / sub).mkdir(parents=True, exist_ok=True)
    scene_gt, scene_info, scene_cam, target_rows = {}, {}, {}, []
    views = _trajectory_views(cfg, scene, scene_id) if cfg.trajectory else None
    for im_id in range(cfg.images_per_scene):
        irng = np.random.default_rng(np.random.SeedSequence([cfg.seed, scene_id, im_id]))
        view = None if views is None else views[im_id]
        gts, infos, cam, counts = _render_image(cfg, ren, scene, irng, sdir, im_id, view)
        scene_gt[str(im_id)], scene_info[str(im_id)], scene_cam[str(im_id)] = gts, infos, cam
        target_rows += [(im_id, o, n) for o, n in sorted(counts.items())]
    for fname, obj in (("scene_gt.json", scene_gt), ("scene_gt_info.json", scene_info),
                       ("scene_camera.json", scene_cam)):
        _write_json_lines(sdir / fname, obj)
    ren.clear_resources("scene/")
    return {"scene_id": scene_id, "targets": target_rows}


def _trajectory_views(cfg: SynthConfig, scene: Scene, scene_id: int) -> list[tuple]:
    """``--trajectory``: (camera, lights, background gain, sensor) of every frame of the scene's path; the
    lights stay fixed in the world and the sensor is the same for the whole sequence."""
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, scene_id, 2**31]))
    cams = orbit_cameras(rng, scene, cfg.images_per_scene, cfg.orbit_deg, cfg.orbit_elevation, cfg.orbit_distance)
    light = sample_lighting(rng, cams[0], scene.centre, scene.shadow_radius)
    bg_gain = tuple(float(x) for x in rng.uniform(0.45, 1.2) * rng.uniform(0.9, 1.1, 3))
    sensor = SensorParams.sample(rng)
    return [(T, move_lighting(light, cams[0], T), bg_gain, sensor) for T in cams]


def _render_image(cfg: SynthConfig, ren: Renderer, scene: Scene, rng: np.random.Generator, sdir: Path,
                  im_id: int, view: tuple | None = None) -> tuple[list, list, dict, dict[int, int]]:
    """Render and write one view; -> (scene_gt rows, scene_gt_info rows, scene_camera entry, visible counts).
    ``view``: (camera, lights, background gain, sensor) given (a trajectory frame); None: drawn from ``rng``."""
    K = cfg.camera.matrix
    if view is None:
        T_w2c = sample_camera(rng, scene, cfg.distance_range, cfg.elevation_range)
        light = sample_lighting(rng, T_w2c, scene.centre, scene.shadow_radius)
        bg_gain = tuple(float(x) for x in rng.uniform(0.45, 1.2) * rng.uniform(0.9, 1.1, 3))
        sensor = SensorParams.sample(rng)
    else:
        T_w2c, light, bg_gain, sensor = view
    items = scene.draw_items(T_w2c)
    n_t = len(scene.targets)
    out = ren.render(items, K, light, background="scene/bg", background_gain=bg_gain)
    rgb = apply_sensor(out.rgb, sensor, rng)
    depth_q = np.round(out.depth / cfg.depth_scale)
    depth_png = np.where((out.depth > 0) & (depth_q <= 65535), depth_q, 0).astype(np.uint16)
    masks = ren.render_masks(items[:n_t], K)
    name = f"{im_id:06d}"
    _imwrite(sdir / "rgb" / f"{name}.{cfg.rgb_ext}", rgb)
    _imwrite(sdir / "depth" / f"{name}.png", depth_png)
    gts, infos = [], []
    counts: dict[int, int] = {}
    for g, (o, it, mo) in enumerate(zip(scene.targets, items, masks)):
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
    cam = {"cam_K": [float(x) for x in K.ravel()], "depth_scale": cfg.depth_scale,
           "cam_R_w2c": [float(x) for x in T_w2c[:3, :3].ravel()], "cam_t_w2c": [float(x) for x in T_w2c[:3, 3]]}
    return gts, infos, cam, counts


# ----------------------------------------------------------------------------------------------
# driver


def record_scene_drop(cfg: SynthConfig, scene_id: int, folder: str) -> str:
    """Run scene ``scene_id``'s physics drop alone and write it to ``folder`` (no EGL, no images)."""
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, scene_id]))
    path = drop_path(folder, scene_id)
    try:
        build_scene(rng, NullRenderer(), _meshes(cfg), cfg.targets_range, cfg.distractors_range,
                    _photos(cfg), cfg.photo_fraction, cfg.upright_fraction, drop=recording_drop(path, scene_id))
    except DropRecorded:
        return str(path)
    raise RuntimeError(f"scene {scene_id}: the scene was built without a physics drop")


def _call(job: tuple) -> object:
    fn, args = job
    return fn(*args)


def _map_scenes(fn, jobs: list[tuple], workers: int, bar, step: int) -> list:
    """``fn(*args)`` for every ``args`` of ``jobs`` in ``workers`` spawned processes (in-process for one),
    advancing ``bar`` by ``step`` per job."""
    if workers <= 1:
        results = []
        for args in jobs:
            results.append(fn(*args))
            bar.update(step)
        return results
    import multiprocessing as mp

    n_proc = min(workers, len(jobs))
    # llvmpipe starts one raster thread per core in every process; split the cores instead
    lp_threads = os.environ.get("LP_NUM_THREADS")
    if lp_threads is None:
        os.environ["LP_NUM_THREADS"] = str(max(1, (os.cpu_count() or 1) // n_proc))
    try:
        pool = mp.get_context("spawn").Pool(n_proc)
    finally:
        if lp_threads is None:
            os.environ.pop("LP_NUM_THREADS", None)
    results = []
    with pool:
        for res in pool.imap_unordered(_call, [(fn, args) for args in jobs]):
            results.append(res)
            bar.update(step)
    return results


def record_drops(cfg: SynthConfig, folder: str, workers: int = 2, progress: bool = True) -> dict:
    """Record the physics drop of every scene of ``cfg`` into ``folder`` (see ``drops``)."""
    from tqdm import tqdm

    Path(folder).mkdir(parents=True, exist_ok=True)
    scene_ids = list(range(cfg.scene_offset, cfg.scene_offset + cfg.scenes))
    t0 = time.perf_counter()
    with tqdm(total=len(scene_ids), unit="scene", desc="drops", disable=not progress, file=sys.stderr) as bar:
        _map_scenes(record_scene_drop, [(cfg, s, folder) for s in scene_ids], workers, bar, 1)
    return {"scenes": len(scene_ids), "seconds": time.perf_counter() - t0}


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
    t0 = time.perf_counter()
    results = _map_scenes(render_scene, [(cfg, s) for s in scene_ids], workers, bar, cfg.images_per_scene)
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
    p.add_argument("--out", help="output dataset folder (scenes are written directly in it); required unless "
                                 "--record-drops is given")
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
    p.add_argument("--backgrounds", metavar="DIR",
                   help="folder of photographs: random crops become backgrounds and table / wall / distractor "
                        "textures (scripts/collect_backgrounds.sh makes one); default: procedural only")
    p.add_argument("--photo-fraction", type=float, default=0.5,
                   help="share of those textures taken from --backgrounds (default 0.5, rest procedural)")
    p.add_argument("--upright-fraction", type=float, default=0.5,
                   help="share of targets dropped standing upright (model +z up, random yaw, tilt <= 10 deg; one "
                        "that cannot stand falls over), the rest from random orientations (default 0.5)")
    p.add_argument("--record-drops", metavar="DIR",
                   help="only run each scene's physics drop (pybullet) and write it to DIR, one JSON per scene; "
                        "no images. Render them later, on a machine without pybullet, with --drops DIR")
    p.add_argument("--drops", metavar="DIR",
                   help="replay the drops recorded in DIR (same models, seed, scenes and options) instead of "
                        "running pybullet")
    p.add_argument("--targets", type=int, nargs=2, metavar=("LO", "HI"),
                   help="target objects per scene, drawn in [LO, HI] (default: 3 .. 10, at most the models)")
    p.add_argument("--trajectory", action="store_true",
                   help="each scene is a video: one static scene, its images consecutive frames of one smooth "
                        "camera path around the cluster (lights fixed in the world, one sensor response)")
    p.add_argument("--orbit-deg", type=float, default=360.0,
                   help="--trajectory: azimuth swept over the whole sequence, degrees (default 360)")
    p.add_argument("--orbit-elevation", type=float, nargs=2, default=(20.0, 50.0), metavar=("LO", "HI"),
                   help="--trajectory: the elevation rises from LO to HI degrees and back (default 20 50)")
    p.add_argument("--orbit-distance", type=float, nargs=2, default=(600.0, 900.0), metavar=("LO", "HI"),
                   help="--trajectory: distance to the cluster centre moves within LO..HI mm (default 600 900)")
    p.add_argument("--no-progress", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if args.record_drops and args.drops:
        parser.error("--record-drops and --drops exclude each other")
    if not args.out and not args.record_drops:
        parser.error("--out is required (unless --record-drops is given)")
    cam = Camera.from_json(args.camera) if args.camera else Camera()
    if args.width or args.height:
        w = args.width or round(cam.width * args.height / cam.height)
        h = args.height or round(cam.height * args.width / cam.width)
        cam = cam.resized(w, h)
    models = args.models if args.models == "procedural" else str(Path(args.models).resolve())
    try:
        cfg = SynthConfig(out=str(Path(args.out or args.record_drops).resolve()), models=models, scenes=args.scenes,
                          images_per_scene=args.images_per_scene, seed=args.seed, scene_offset=args.scene_offset,
                          camera=cam, depth_scale=args.depth_scale, ssaa=args.ssaa, rgb_ext=args.rgb_format,
                          backgrounds=str(Path(args.backgrounds).resolve()) if args.backgrounds else None,
                          photo_fraction=args.photo_fraction, upright_fraction=args.upright_fraction,
                          drops=str(Path(args.drops).resolve()) if args.drops else None,
                          targets_range=tuple(args.targets) if args.targets else None,
                          trajectory=args.trajectory, orbit_deg=args.orbit_deg,
                          orbit_elevation=tuple(args.orbit_elevation), orbit_distance=tuple(args.orbit_distance))
        if cfg.targets_range is not None and not 1 <= cfg.targets_range[0] <= cfg.targets_range[1]:
            raise ValueError(f"--targets must be 1 <= LO <= HI, got {list(cfg.targets_range)}")
        if cfg.drops and not Path(cfg.drops).is_dir():
            raise FileNotFoundError(f"--drops: {args.drops} is not a folder")
        if cfg.backgrounds:
            PhotoSource(cfg.backgrounds)  # fail early, in the parent
        if cfg.models != "procedural" or cfg.targets_range is not None:
            n_models = len(load_objects(cfg.models)[0])  # fail early, in the parent
            if cfg.targets_range is not None and cfg.targets_range[1] > n_models:
                raise ValueError(f"--targets: HI {cfg.targets_range[1]} exceeds the {n_models} models")
    except (ValueError, FileNotFoundError) as e:
        print(f"crt6d synth: {e}", file=sys.stderr)
        return 2
    if args.record_drops:
        stats = record_drops(cfg, args.record_drops, workers=args.workers, progress=not args.no_progress)
        print(f"recorded {stats['scenes']} drops in {args.record_drops} in {stats['seconds']:.1f} s")
        return 0
    stats = generate(cfg, workers=args.workers, progress=not args.no_progress)
    print(f"wrote {stats['images']} images to {cfg.out} in {stats['seconds']:.1f} s "
          f"({stats['images_per_second']:.2f} images/s, {args.workers} worker(s))")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
