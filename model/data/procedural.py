"""Built-in procedural object set: textured primitives with known symmetries (mm, BOP conventions).

Fresh machines and tests have no real object models, so the project ships six objects built from
code. Each mesh is centred on its bounding-box centre, tessellated on a ~4 mm grid so per-vertex
colours can carry a texture, and geometrically closed (every patch edge is shared with another patch
once vertices are merged by position; patches keep their own vertices so edges stay sharp).

    id  name       size (mm)        symmetries (besides identity)
    1   lblock     120 x 80 x 60    none (L-shaped, every face painted differently)
    2   box        140 x 90 x 60    discrete: 180 deg about z (top and bottom differ)
    3   can        r 35, h 110      continuous about z (texture depends on height only)
    4   mug        112 x 80 x 96    none (hollow cup + handle, logo on one side)
    5   hexprism   R 45, h 40       discrete: 120 and 240 deg about z (sides alternate 2 colours)
    6   bottle     r 32, h 140      none: the geometry is a solid of revolution, the label breaks it

``procedural_objects()`` -> (meshes, infos); ``write_procedural_models(dir)`` writes a BOP models
folder. The primitive builders (``box_mesh``, ``lathe_mesh``, ``voxel_mesh``) are public so the
synthetic generator can make random distractors from them.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

from crt6d.model.data.mesh import Mesh, write_ply

__all__ = [
    "PROCEDURAL_NAMES",
    "procedural_objects",
    "write_procedural_models",
    "models_info_entry",
    "mesh_diameter",
    "box_mesh",
    "lathe_mesh",
    "voxel_mesh",
    "rotation_about",
]

PROCEDURAL_NAMES: dict[int, str] = {1: "lblock", 2: "box", 3: "can", 4: "mug", 5: "hexprism", 6: "bottle"}

ColourFn = Callable[[np.ndarray, np.ndarray], np.ndarray]  # (p [V,3] mm, n [V,3]) -> rgb [V,3] in [0,1]


# ----------------------------------------------------------------------------------------------
# patch assembly


class _Builder:
    """Collects patches; each patch has its own vertices, normals = area-weighted face normals."""

    def __init__(self) -> None:
        self.verts: list[np.ndarray] = []
        self.faces: list[np.ndarray] = []
        self.normals: list[np.ndarray] = []
        self.n = 0

    def add(self, verts: np.ndarray, faces: np.ndarray, outward: np.ndarray) -> None:
        """Add a patch; ``outward`` [F,3] is the expected outward direction per face (fixes winding)."""
        verts = np.asarray(verts, np.float64)
        faces = np.asarray(faces, np.int64)
        a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
        fn = np.cross(b - a, c - a)
        flip = np.einsum("ij,ij->i", fn, outward) < 0
        faces = faces.copy()
        faces[flip] = faces[flip][:, [0, 2, 1]]
        fn[flip] = -fn[flip]
        vn = np.zeros_like(verts)
        for k in range(3):
            np.add.at(vn, faces[:, k], fn)
        vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)
        self.verts.append(verts)
        self.normals.append(vn)
        self.faces.append(faces + self.n)
        self.n += len(verts)

    def build(self, colour: ColourFn | None = None, centre: bool = True) -> Mesh:
        v = np.concatenate(self.verts)
        n = np.concatenate(self.normals)
        f = np.concatenate(self.faces)
        if centre:
            v = v - 0.5 * (v.min(0) + v.max(0))
        rgb = None
        if colour is not None:
            rgb = np.clip(np.round(colour(v, n) * 255.0), 0, 255).astype(np.uint8)
        return Mesh(v.astype(np.float32), f.astype(np.int32), rgb, n.astype(np.float32))


def _grid(n_u: int, n_v: int) -> np.ndarray:
    """Two triangles per cell of an (n_u+1) x (n_v+1) vertex grid laid out row-major in u."""
    i, j = np.meshgrid(np.arange(n_u), np.arange(n_v), indexing="ij")
    a = (i * (n_v + 1) + j).ravel()
    b, c, d = a + (n_v + 1), a + (n_v + 2), a + 1
    return np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def _add_quad(bld: _Builder, origin, du, dv, step: float, outward) -> None:
    origin, du, dv = (np.asarray(x, np.float64) for x in (origin, du, dv))
    n_u = max(1, int(math.ceil(np.linalg.norm(du) / step - 1e-9)))
    n_v = max(1, int(math.ceil(np.linalg.norm(dv) / step - 1e-9)))
    s, t = np.meshgrid(np.arange(n_u + 1) / n_u, np.arange(n_v + 1) / n_v, indexing="ij")
    verts = origin + s.reshape(-1, 1) * du + t.reshape(-1, 1) * dv
    faces = _grid(n_u, n_v)
    bld.add(verts, faces, np.broadcast_to(np.asarray(outward, np.float64), (len(faces), 3)))


def _box_into(bld: _Builder, lo, hi, step: float) -> None:
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    size = hi - lo
    for axis in range(3):
        u, v = (axis + 1) % 3, (axis + 2) % 3
        du, dv = np.zeros(3), np.zeros(3)
        du[u], dv[v] = size[u], size[v]
        for side in (0, 1):
            origin = lo.copy()
            origin[axis] = hi[axis] if side else lo[axis]
            out = np.zeros(3)
            out[axis] = 1.0 if side else -1.0
            _add_quad(bld, origin, du, dv, step, out)


def box_mesh(size, step: float = 4.0, colour: ColourFn | None = None) -> Mesh:
    """Closed box of ``size`` (x, y, z) mm centred at the origin."""
    size = np.asarray(size, np.float64)
    bld = _Builder()
    _box_into(bld, -size / 2, size / 2, step)
    return bld.build(colour)


def voxel_mesh(occupancy: np.ndarray, cell, step: float = 4.0, colour: ColourFn | None = None) -> Mesh:
    """Boundary surface of the occupied cells of a boolean grid [nx,ny,nz] with cell size (mm).

    The occupancy must be face-connected without edge-only contacts, so the surface is a manifold.
    """
    occ = np.pad(np.asarray(occupancy, bool), 1)
    cell = np.asarray(cell, np.float64) * np.ones(3)
    bld = _Builder()
    for axis in range(3):
        u, v = (axis + 1) % 3, (axis + 2) % 3
        du, dv = np.zeros(3), np.zeros(3)
        du[u], dv[v] = cell[u], cell[v]
        for sign in (-1, 1):
            shifted = np.roll(occ, -sign, axis=axis)
            for idx in np.argwhere(occ & ~shifted):
                ijk = idx - 1  # unpadded cell index
                origin = ijk * cell
                if sign > 0:
                    origin[axis] += cell[axis]
                out = np.zeros(3)
                out[axis] = float(sign)
                _add_quad(bld, origin, du, dv, step, out)
    return bld.build(colour)


def lathe_mesh(profile, n_seg: int = 64, step: float = 4.0, smooth: bool = True, phase: float = 0.0,
               colour: ColourFn | None = None) -> Mesh:
    """Solid of revolution about z from a profile [(r, z), ...] that starts and ends on the axis (r=0).

    ``smooth``: one patch per profile segment around the full circle (vertex normals vary with the
    angle); otherwise every one of the ``n_seg`` facets is flat (prisms, e.g. ``n_seg=6`` = hexagon).
    Angles are ``phase + 2*pi*k/n_seg``.
    """
    prof = np.asarray(profile, np.float64)
    if prof[0, 0] != 0 or prof[-1, 0] != 0:
        raise ValueError("profile must start and end on the axis (r = 0)")
    ang = phase + 2 * np.pi * np.arange(n_seg + 1) / n_seg
    bld = _Builder()
    for (r0, z0), (r1, z1) in zip(prof[:-1], prof[1:]):
        length = math.hypot(r1 - r0, z1 - z0)
        if length == 0:
            continue
        n_rows = max(1, int(math.ceil(length / step)))
        w = np.arange(n_rows + 1) / n_rows
        rr, zz = r0 + (r1 - r0) * w, z0 + (z1 - z0) * w
        n_rz = np.array([z1 - z0, -(r1 - r0)]) / length  # outward normal in the (r, z) half-plane
        if smooth:  # one patch around the circle, the seam shares its vertices
            _lathe_band(bld, rr, zz, n_rz, ang[:-1], closed=True)
        else:
            for k in range(n_seg):
                a0, a1 = ang[k], ang[k + 1]
                chord = 2 * max(rr.max(), 1e-9) * math.sin((a1 - a0) / 2)
                m = max(1, int(math.ceil(chord / step)))
                _lathe_facet(bld, rr, zz, n_rz, a0, a1, m)
    return bld.build(colour)


def _rows_to_faces(rows: list[np.ndarray], closed: bool) -> np.ndarray:
    """Triangles between consecutive rows of vertex indices (a row of length 1 is a pole)."""
    faces = []
    for ra, rb in zip(rows[:-1], rows[1:]):
        if len(ra) == 1 and len(rb) == 1:
            continue
        if len(ra) == 1 or len(rb) == 1:
            pole, ring = (ra[0], rb) if len(ra) == 1 else (rb[0], ra)
            nxt = np.roll(ring, -1) if closed else ring[1:]
            cur = ring if closed else ring[:-1]
            faces.append(np.stack([np.full(len(cur), pole), cur, nxt], 1))
            continue
        a, b = ra, rb
        a2 = np.roll(a, -1) if closed else a[1:]
        b2 = np.roll(b, -1) if closed else b[1:]
        a1 = a if closed else a[:-1]
        b1 = b if closed else b[:-1]
        faces.append(np.stack([a1, b1, b2], 1))
        faces.append(np.stack([a1, b2, a2], 1))
    return np.concatenate(faces) if faces else np.zeros((0, 3), np.int64)


def _outward_for(verts: np.ndarray, faces: np.ndarray, n_rz: np.ndarray, facet_angle: float | None):
    cen = verts[faces].mean(1)
    th = np.arctan2(cen[:, 1], cen[:, 0]) if facet_angle is None else np.full(len(cen), facet_angle)
    return np.stack([n_rz[0] * np.cos(th), n_rz[0] * np.sin(th), np.full(len(th), n_rz[1])], 1)


def _lathe_band(bld, rr, zz, n_rz, ang, closed: bool) -> None:
    verts, rows = [], []
    for r, z in zip(rr, zz):
        start = sum(len(x) for x in verts)
        if r == 0:
            verts.append(np.array([[0.0, 0.0, z]]))
        else:
            verts.append(np.stack([r * np.cos(ang), r * np.sin(ang), np.full(len(ang), z)], 1))
        rows.append(np.arange(start, start + len(verts[-1])))
    v = np.concatenate(verts)
    f = _rows_to_faces(rows, closed)
    bld.add(v, f, _outward_for(v, f, n_rz, None))


def _lathe_facet(bld, rr, zz, n_rz, a0: float, a1: float, m: int) -> None:
    s = np.arange(m + 1) / m
    verts, rows = [], []
    for r, z in zip(rr, zz):
        start = sum(len(x) for x in verts)
        if r == 0:
            verts.append(np.array([[0.0, 0.0, z]]))
        else:
            p0 = np.array([r * math.cos(a0), r * math.sin(a0)])
            p1 = np.array([r * math.cos(a1), r * math.sin(a1)])
            xy = p0 + s[:, None] * (p1 - p0)
            verts.append(np.concatenate([xy, np.full((m + 1, 1), z)], 1))
        rows.append(np.arange(start, start + len(verts[-1])))
    v = np.concatenate(verts)
    f = _rows_to_faces(rows, closed=False)
    bld.add(v, f, _outward_for(v, f, n_rz, 0.5 * (a0 + a1)))


# ----------------------------------------------------------------------------------------------
# colour helpers (all deterministic functions of position/normal)


def _c(*rgb) -> np.ndarray:
    return np.asarray(rgb, np.float64) / 255.0


def _mix(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    w = np.clip(w, 0, 1)[:, None]
    return a * (1 - w) + b * w


def _hash_noise(q: np.ndarray, cell: float, seed: int) -> np.ndarray:
    """Smooth value noise in [0,1] of 3D points (trilinear interpolation of hashed lattice values)."""
    x = q / cell
    i = np.floor(x).astype(np.int64)
    f = x - i
    f = f * f * (3 - 2 * f)
    out = np.zeros(len(q))
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                h = (i[:, 0] + dx) * 73856093 ^ (i[:, 1] + dy) * 19349663 ^ (i[:, 2] + dz) * 83492791 ^ seed
                h = (h * 2654435761) & 0xFFFFFFFF
                val = (h % 1024) / 1023.0
                wx = f[:, 0] if dx else 1 - f[:, 0]
                wy = f[:, 1] if dy else 1 - f[:, 1]
                wz = f[:, 2] if dz else 1 - f[:, 2]
                out += val * wx * wy * wz
    return out


def _colour_lblock(p, n):
    # each of the 6 normal directions gets its own paint; noise + a stripe pattern on top
    palette = {(0, 1): _c(200, 40, 40), (0, -1): _c(40, 170, 60), (1, 1): _c(40, 70, 200),
               (1, -1): _c(230, 200, 40), (2, 1): _c(230, 120, 30), (2, -1): _c(150, 60, 170)}
    axis = np.argmax(np.abs(n), 1)
    sign = np.sign(n[np.arange(len(n)), axis]).astype(int)
    base = np.stack([palette[(int(a), int(s))] for a, s in zip(axis, sign)])
    noise = _hash_noise(p, 12.0, 1)
    stripe = (np.floor((p[:, 0] + 0.5 * p[:, 1] + p[:, 2]) / 14.0) % 2)
    col = base * (0.75 + 0.35 * noise)[:, None]
    return _mix(col, np.ones(3), 0.35 * stripe)


def _canon_rz180(p):
    """Representative of {p, Rz(180) p}: the one with x > 0 (ties: y >= 0)."""
    q = p.copy()
    swap = (p[:, 0] < -1e-6) | ((np.abs(p[:, 0]) <= 1e-6) & (p[:, 1] < 0))
    q[swap, :2] *= -1
    return q


def _colour_box(p, n):
    q = _canon_rz180(p)
    base = _mix(_c(60, 110, 190), _c(230, 230, 225), (q[:, 2] > 0).astype(float))  # top half light
    checker = ((np.floor(q[:, 0] / 18.0) + np.floor(q[:, 1] / 18.0) + np.floor(q[:, 2] / 18.0)) % 2)
    col = _mix(base, _c(20, 30, 60), 0.45 * checker)
    # a red band above the middle all around: z-asymmetric, so the Rx/Ry flips stay broken
    band = np.abs(q[:, 2] - 12.0) < 6.0
    col[band] = _c(220, 50, 40)
    top = n[:, 2] > 0.9
    col[top] = _mix(col[top], _c(250, 200, 50), 0.6 * (np.hypot(q[top, 0] - 30, q[top, 1]) < 18))
    return col * (0.85 + 0.15 * _hash_noise(q, 10.0, 2))[:, None]


def _colour_can(p, n):
    z = p[:, 2]
    r = np.hypot(p[:, 0], p[:, 1])
    bands = np.sin(z / 6.0) * 0.5 + 0.5
    col = _mix(_c(190, 20, 30), _c(245, 245, 240), (np.abs(z - 8.0) < 14.0).astype(float))
    col = _mix(col, _c(30, 30, 30), 0.25 * bands)
    cap_top = n[:, 2] > 0.9
    cap_bot = n[:, 2] < -0.9
    col[cap_top] = _mix(np.broadcast_to(_c(200, 200, 205), (cap_top.sum(), 3)), _c(90, 90, 95),
                        (np.sin(r[cap_top] / 2.5) > 0.3).astype(float))
    col[cap_bot] = _c(60, 50, 45)
    return col


def _colour_mug(p, n):
    col = np.broadcast_to(_c(235, 225, 200), (len(p), 3)).copy()
    col = col * (0.9 + 0.1 * _hash_noise(p, 8.0, 3))[:, None]
    # rim band near the top, brown inside (inner faces point towards the axis)
    radial_in = (p[:, 0] * n[:, 0] + p[:, 1] * n[:, 1]) < -1.0
    col[p[:, 2] > p[:, 2].max() - 10] = _c(40, 90, 160)
    col[radial_in] = _c(120, 70, 40)
    # logo only on the -y face, off-centre (breaks the mirror and any rotation)
    logo = (n[:, 1] < -0.9) & (np.hypot(p[:, 0] + 12.0, p[:, 2] - 4.0) < 16.0)
    col[logo] = _c(210, 40, 40)
    logo2 = (n[:, 1] < -0.9) & (np.abs(p[:, 0] - 18.0) < 5.0) & (np.abs(p[:, 2] + 10) < 22)
    col[logo2] = _c(30, 140, 60)
    return col


def _colour_hex(p, n):
    th = np.arctan2(p[:, 1], p[:, 0])
    # side facets k = 0..5 centred at angles (k + 0.5) * 60 deg; alternate colours with period 2
    k = np.floor(np.mod(np.arctan2(n[:, 1], n[:, 0]), 2 * np.pi) / (np.pi / 3)).astype(int) % 2
    col = np.where(k[:, None] == 0, _c(30, 160, 150), _c(240, 140, 40))
    col = col * (0.8 + 0.2 * (np.floor(p[:, 2] / 8.0) % 2))[:, None]
    r = np.hypot(p[:, 0], p[:, 1])
    top = n[:, 2] > 0.9
    star = np.cos(3 * th) > 0.6 - 0.015 * r  # three-armed star on the top
    col[top] = np.where(star[top, None], _c(250, 250, 250), _c(70, 40, 120))
    col[n[:, 2] < -0.9] = _c(50, 50, 50)
    return col


def _colour_bottle(p, n):
    z = p[:, 2]
    th = np.arctan2(p[:, 1], p[:, 0])
    col = _mix(_c(40, 120, 60), _c(20, 70, 30), 0.5 + 0.5 * np.sin(z / 9.0))
    label = (z > -45) & (z < 5)
    col[label] = _c(240, 235, 210)
    # logo on one side of the label only
    logo = label & (np.abs(np.angle(np.exp(1j * (th - 0.6)))) < 0.55) & (np.abs(z + 20) < 16)
    col[logo] = _c(200, 30, 40)
    text = label & (np.abs(np.angle(np.exp(1j * (th + 2.2)))) < 0.9) & (np.abs(z + 33) < 3)
    col[text] = _c(20, 20, 20)
    col[z > 40] = _c(200, 170, 60)
    return col


# ----------------------------------------------------------------------------------------------
# objects


def rotation_about(axis, angle: float) -> np.ndarray:
    """3x3 rotation by ``angle`` (rad) about ``axis`` (Rodrigues)."""
    a = np.asarray(axis, np.float64)
    a = a / np.linalg.norm(a)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)


def _sym4(R: np.ndarray) -> list[float]:
    T = np.eye(4)
    T[:3, :3] = R
    T[np.abs(T) < 1e-12] = 0.0
    return [float(round(x, 12)) for x in T.ravel()]


def mesh_diameter(vertices: np.ndarray) -> float:
    """Largest distance between two vertices (mm), via the convex hull."""
    v = np.asarray(vertices, np.float64)
    try:
        from scipy.spatial import ConvexHull

        v = v[ConvexHull(v).vertices]
    except Exception:  # degenerate or scipy missing: brute force below
        pass
    best = 0.0
    for i in range(0, len(v), 2048):
        d = np.linalg.norm(v[i:i + 2048, None, :] - v[None, :, :], axis=-1)
        best = max(best, float(d.max()))
    return best


def models_info_entry(mesh: Mesh, symmetries_discrete=None, symmetries_continuous=None) -> dict:
    """BOP ``models_info.json`` entry for ``mesh`` (diameter, min_*, size_*, symmetries when given)."""
    v = mesh.vertices.astype(np.float64)
    lo, hi = v.min(0), v.max(0)
    info = {"diameter": round(mesh_diameter(v), 6)}
    for k, ax in enumerate("xyz"):
        info[f"min_{ax}"] = round(float(lo[k]), 6)
    for k, ax in enumerate("xyz"):
        info[f"size_{ax}"] = round(float(hi[k] - lo[k]), 6)
    if symmetries_discrete:
        info["symmetries_discrete"] = [list(s) for s in symmetries_discrete]
    if symmetries_continuous:
        info["symmetries_continuous"] = [dict(s) for s in symmetries_continuous]
    return info


def _lblock() -> Mesh:
    occ = np.zeros((6, 4, 3), bool)
    occ[:, :2, :] = True  # long arm 120 x 40
    occ[:2, 2:, :] = True  # short arm 40 x 40 -> L of 120 x 80 in xy, 60 high
    return voxel_mesh(occ, (20.0, 20.0, 20.0), colour=_colour_lblock)


def _mug() -> Mesh:
    occ = np.zeros((7, 5, 6), bool)
    occ[:5, :, :] = True
    occ[1:4, 1:4, 1:] = False  # hollow, open at the top
    for ijk in [(5, 2, 1), (6, 2, 1), (6, 2, 2), (6, 2, 3), (6, 2, 4), (5, 2, 4)]:
        occ[ijk] = True  # C-shaped handle on +x
    return voxel_mesh(occ, (16.0, 16.0, 16.0), colour=_colour_mug)


def procedural_objects() -> tuple[dict[int, Mesh], dict[int, dict]]:
    """The built-in object set: ``({obj_id: Mesh}, {obj_id: models_info entry})``. Deterministic."""
    rz = lambda deg: rotation_about([0, 0, 1], math.radians(deg))  # noqa: E731
    meshes = {
        1: _lblock(),
        2: box_mesh((140.0, 90.0, 60.0), colour=_colour_box),
        3: lathe_mesh([(0, -55), (35, -55), (35, 55), (0, 55)], n_seg=72, colour=_colour_can),
        4: _mug(),
        5: lathe_mesh([(0, -20), (45, -20), (45, 20), (0, 20)], n_seg=6, smooth=False,
                      colour=_colour_hex),
        6: lathe_mesh([(0, -70), (32, -70), (32, 15), (26, 32), (13, 45), (12, 70), (0, 70)], n_seg=64,
                      colour=_colour_bottle),
    }
    sym_d = {2: [_sym4(rz(180))], 5: [_sym4(rz(120)), _sym4(rz(240))]}
    sym_c = {3: [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
    infos = {oid: models_info_entry(m, sym_d.get(oid), sym_c.get(oid)) for oid, m in meshes.items()}
    return meshes, infos


def write_procedural_models(out_dir: str | Path) -> Path:
    """Write the procedural set as a BOP models folder (``obj_00000N.ply`` + ``models_info.json``)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    meshes, infos = procedural_objects()
    for oid, mesh in meshes.items():
        write_ply(out / f"obj_{oid:06d}.ply", mesh)
    with open(out / "models_info.json", "w") as f:
        json.dump({str(k): v for k, v in infos.items()}, f, indent=1)
    return out
