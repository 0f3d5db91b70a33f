"""Scene composition for ``crt6d synth``: what is on the table, where the camera and the lights are.

World frame: z up, table = plane z = 0, mm. ``build_scene`` draws, in a fixed order from one
generator, the target subset, the distractor primitives, the physics drop, the table (random texture
or a marker board), an optional marker board under the cluster, 0-3 textured walls, the far
background texture and the materials; it uploads the scene's meshes and textures to the renderer
under ``scene/`` keys (the caller releases them). ``sample_camera`` / ``sample_lighting`` draw the
per-image camera and lights.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from crt6d.model.data.mesh import Mesh
from crt6d.model.data.physics import drop_objects
from crt6d.model.data.render import DrawItem, Lighting, Renderer
from crt6d.model.data.synth_textures import PhotoSource, marker_board, random_distractor, scene_texture

__all__ = ["Scene", "build_scene", "sample_camera", "sample_lighting", "orbit_cameras", "move_lighting"]

_WARM = np.array([1.0, 0.82, 0.62])
_COOL = np.array([0.78, 0.88, 1.0])


@dataclasses.dataclass
class Scene:
    """One physics drop. ``targets[i]`` is drawn with instance id ``i + 1``; poses are model->world."""

    targets: list[int]
    target_poses: list[np.ndarray]
    target_materials: list[dict]
    distractor_poses: list[np.ndarray]
    distractor_materials: list[dict]
    static: list[DrawItem]                      # props, poses model->world
    walls: dict[int, tuple[np.ndarray, float]]  # static index -> (inward normal, distance from centre)
    centre: np.ndarray                          # mean target centre (world mm)
    bounds: list[tuple[np.ndarray, float]]      # bounding spheres of all dropped bodies
    shadow_radius: float

    def draw_items(self, T_w2c: np.ndarray) -> list[DrawItem]:
        """Camera-frame draw list: targets first (ids 1..N), then distractors and props (id 0).
        Walls the camera stands behind are left out of the view."""
        items = [DrawItem(f"obj/{o}", T_w2c @ P, i + 1, **m)
                 for i, (o, P, m) in enumerate(zip(self.targets, self.target_poses, self.target_materials))]
        items += [DrawItem(f"scene/d{j}", T_w2c @ P, 0, **m)
                  for j, (P, m) in enumerate(zip(self.distractor_poses, self.distractor_materials))]
        eye = -T_w2c[:3, :3].T @ T_w2c[:3, 3]
        for k, s in enumerate(self.static):
            if k in self.walls and float(np.dot(eye - self.centre, -self.walls[k][0])) > self.walls[k][1] - 50.0:
                continue
            items.append(dataclasses.replace(s, pose=T_w2c @ s.pose))
        return items


def build_scene(rng: np.random.Generator, ren: Renderer, meshes: dict[int, Mesh],
                targets_range: tuple[int, int] | None, distractors_range: tuple[int, int],
                photos: PhotoSource | None = None, photo_fraction: float = 0.5,
                upright_fraction: float = 0.0, drop=drop_objects) -> Scene:
    """Draw a scene (see the module docstring); target meshes must be uploaded as ``obj/<id>``.
    With ``photos`` each background, table, wall and distractor texture is a crop of a real photo
    with probability ``photo_fraction`` (else procedural). Each target starts its drop standing upright
    (model +z up, random yaw) with probability ``upright_fraction``, else at a random orientation.
    ``drop``: the physics drop (``physics.drop_objects``, or a recorded one from ``drops``)."""
    obj_ids = sorted(meshes)
    lo, hi = targets_range or (min(3, len(obj_ids)), min(len(obj_ids), 10))
    n_t = int(rng.integers(lo, hi + 1))
    targets = [int(x) for x in rng.choice(obj_ids, size=n_t, replace=False)]
    n_d = int(rng.integers(distractors_range[0], distractors_range[1] + 1))
    distractors = [random_distractor(rng, photos, photo_fraction) for _ in range(n_d)]
    for j, d in enumerate(distractors):
        ren.add_mesh(f"scene/d{j}", d)
    vsets = [meshes[o].vertices for o in targets] + [d.vertices for d in distractors]
    radii = [float(np.linalg.norm(v, axis=1).max()) for v in vsets]
    spread = rng.uniform(0.5, 1.0) * (40.0 + 35.0 * math.sqrt(len(vsets))) + 0.3 * float(np.median(radii))
    upright = None
    if upright_fraction > 0:  # no draw at 0: earlier seeds render as before
        upright = [bool(rng.random() < upright_fraction) for _ in targets] + [False] * n_d
    poses_w = drop(vsets, rng, spread=spread, upright=upright)
    t_pos = np.array([poses_w[i][:3, 3] + poses_w[i][:3, :3] @ (0.5 * (vsets[i].min(0) + vsets[i].max(0)))
                      for i in range(len(targets))])
    centre = t_pos.mean(axis=0)

    static: list[DrawItem] = []
    walls: dict[int, tuple[np.ndarray, float]] = {}
    size = rng.uniform(1200, 2600)
    tex, is_photo = ((marker_board(rng, 512), False) if rng.random() < 0.2 else
                     scene_texture(rng, 512, photos, photo_fraction, with_kind=True))
    # texture period (mm): photos are pictures of things, so they repeat less (no visible tiling)
    table, uv = _plane(size, size, rng.uniform(500, 1800) if is_photo else rng.uniform(120, 900), rng)
    ren.add_mesh("scene/table", table, uv)
    ren.add_texture("scene/table", tex)
    T = np.eye(4)
    T[:2, 3] = centre[:2] + rng.normal(0, 150, 2)
    static.append(DrawItem("scene/table", T, 0, texture="scene/table", two_sided=True, casts_shadow=False,
                           **_material(rng, 0.3)))
    if rng.random() < 0.4:  # a marker board under the cluster, as in LM-O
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
        tex, is_photo = scene_texture(rng, 256 if photos is None else 512, photos, photo_fraction, with_kind=True)
        wall, uv = _plane(rng.uniform(1500, 4000), rng.uniform(1200, 3000),
                          rng.uniform(800, 2500) if is_photo else rng.uniform(150, 1500), rng)
        ren.add_mesh(f"scene/w{w}", wall, uv)
        ren.add_texture(f"scene/w{w}", tex)
        az, dist = rng.uniform(0, 2 * np.pi), rng.uniform(500, 2200)
        n_in = -np.array([math.cos(az), math.sin(az), 0.0])  # the wall faces the cluster
        T = np.eye(4)
        T[:3, :3] = np.stack([np.cross([0, 0, 1.0], n_in), [0, 0, 1.0], n_in], axis=1)
        T[:3, 3] = centre - n_in * dist
        T[2, 3] = 600.0
        static.append(DrawItem(f"scene/w{w}", T, 0, texture=f"scene/w{w}", two_sided=True, casts_shadow=False,
                               **_material(rng, 0.3)))
        walls[len(static) - 1] = (n_in, dist)
    if photos is not None and rng.random() < photo_fraction:  # a photo behind it all, at image aspect
        bw = min(ren.width, 640)
        ren.add_texture("scene/bg", photos.crop(rng, bw, max(1, round(bw * ren.height / ren.width))))
    else:
        ren.add_texture("scene/bg", scene_texture(rng, 256))
    t_mats = [_material(rng, 0.5, 0.15) for _ in targets]
    d_mats = [_material(rng, 0.8, 0.3) for _ in distractors]
    bounds = [(poses_w[i][:3, 3] + poses_w[i][:3, :3] @ (0.5 * (v.min(0) + v.max(0))),
               0.5 * float(np.linalg.norm(v.max(0) - v.min(0)))) for i, v in enumerate(vsets)]
    shadow_radius = max(float(np.linalg.norm(c - centre)) + r for c, r in bounds) + 20.0
    return Scene(targets, poses_w[:n_t], t_mats, poses_w[n_t:], d_mats, static, walls, centre, bounds,
                 shadow_radius)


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




def _material(rng: np.random.Generator, spec_max: float, jitter_max: float = 0.0) -> dict:
    """Albedo gain (tint + brightness) and bias, per-vertex jitter, specular strength and exponent."""
    gain = rng.uniform(0.88, 1.12, 3) * rng.uniform(0.8, 1.2)
    bias = rng.uniform(-0.03, 0.03, 3)
    return {"gain": tuple(float(x) for x in gain), "bias": tuple(float(x) for x in bias),
            "specular": float(rng.uniform(0, spec_max)), "shininess": float(2 ** rng.uniform(2, 7)),
            "vertex_jitter": float(rng.uniform(0, jitter_max)), "jitter_seed": float(rng.uniform(0, 100))}




def sample_lighting(rng: np.random.Generator, T_w2c: np.ndarray, centre: np.ndarray, radius: float) -> Lighting:
    """Ambient + 1-4 directional lights (from the upper hemisphere, sometimes one at the camera), one
    warm-to-cool colour temperature with per-light jitter; light 0 is the strongest and casts shadows
    within ``radius`` of ``centre`` (world mm)."""
    R_w2c = T_w2c[:3, :3]
    n = int(rng.integers(1, 5))
    temp = rng.uniform(0, 1)
    dirs, cols = [], []
    total = rng.uniform(0.7, 1.6)  # linear light; the sensor's auto exposure sets the overall level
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
    amb = (_WARM * (1 - t_a) + _COOL * t_a) * rng.uniform(0.12, 0.45)
    shadow_c = T_w2c[:3, :3] @ centre + T_w2c[:3, 3]
    return Lighting(tuple(float(x) for x in amb), dirs, cols, shadow_centre=tuple(float(x) for x in shadow_c),
                    shadow_radius=radius, shadow_strength=float(rng.uniform(0.35, 0.9)))




def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])




def sample_camera(rng: np.random.Generator, scene: Scene, distance_range: tuple[float, float],
                  elevation_range: tuple[float, float]) -> np.ndarray:
    """World->camera pose: distance/elevation/azimuth around the cluster, small look-at offset, roll.
    Retries (up to 30) when the camera would sit inside or right next to an object."""
    centre, bounds = scene.centre, scene.bounds
    for _ in range(30):
        d = rng.uniform(*distance_range)
        el = math.radians(rng.uniform(*elevation_range))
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


def orbit_cameras(rng: np.random.Generator, scene: Scene, n: int, orbit_deg: float,
                  elevation_range: tuple[float, float], distance_range: tuple[float, float]) -> list[np.ndarray]:
    """``n`` world->camera poses along one smooth path around the cluster (``crt6d synth --trajectory``):
    the azimuth sweeps ``orbit_deg`` degrees at a constant rate (start and direction drawn from ``rng``),
    the elevation rises from the low end of ``elevation_range`` to the high end and back once, the
    distance goes through ``distance_range`` twice (both as cosines, so speed is smooth and the path
    starts and ends at the low ends); the camera always looks at the cluster centre with one small,
    constant roll."""
    az0 = rng.uniform(0, 2 * np.pi)
    direction = 1.0 if rng.random() < 0.5 else -1.0
    roll = math.radians(rng.normal(0, 3.0))
    look = scene.centre.copy()
    look[2] = max(look[2], 0.0)
    el_lo, el_hi = (math.radians(x) for x in elevation_range)
    d_lo, d_hi = distance_range
    out = []
    for k in range(n):
        s = k / max(1, n - 1)
        az = az0 + direction * math.radians(orbit_deg) * s
        el = el_lo + (el_hi - el_lo) * (0.5 - 0.5 * math.cos(2 * math.pi * s))
        d = d_lo + (d_hi - d_lo) * (0.5 - 0.5 * math.cos(4 * math.pi * s))
        eye = look + d * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        out.append(_look_at(eye, look, roll))
    return out


def move_lighting(light: Lighting, T_from: np.ndarray, T_to: np.ndarray) -> Lighting:
    """The same world-fixed lights (drawn for the camera ``T_from``, world->camera) seen from ``T_to``:
    directions and the shadow centre are re-expressed in the new camera frame."""
    R = T_to[:3, :3] @ T_from[:3, :3].T
    dirs = [tuple(float(x) for x in R @ np.asarray(d, np.float64)) for d in light.directions]
    centre = light.shadow_centre
    if centre is not None:
        world = T_from[:3, :3].T @ (np.asarray(centre, np.float64) - T_from[:3, 3])
        centre = tuple(float(x) for x in T_to[:3, :3] @ world + T_to[:3, 3])
    return dataclasses.replace(light, directions=dirs, shadow_centre=centre)
