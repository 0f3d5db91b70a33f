"""The object set one model serves: ids, names, sizes, symmetries, FPS keypoints and model points.

Built from any BOP ``models`` folder (``models_info.json`` + ``obj_XXXXXX.ply``, mm) or from meshes in
memory (the procedural set), and stored whole inside checkpoints (``to_dict``/``from_dict``), so a
server needs no meshes.

* ``keypoints`` [N,K,3]: farthest point sampling (FPS) over dense area-weighted surface samples, started
  from the sample farthest from the centroid (PVNet practice; deterministic).
* ``model_points`` [N,M,3]: area-weighted surface samples for losses and metrics.
* ``symmetries``: per object [S,4,4] (identity first), BOP ``symmetries_discrete`` combined with
  ``symmetries_continuous`` discretised into ``n_continuous_steps`` rotations (BOP toolkit semantics:
  every continuous step composed with every discrete one). The raw annotations are kept in
  ``symmetry_info`` so evaluation can re-discretise at BOP's finer step.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np

from crt6d.model.data.mesh import Mesh, read_ply
from crt6d.model.symmetry import symmetry_transforms

LMO_NAMES = {1: "ape", 5: "can", 6: "cat", 8: "driller", 9: "duck", 10: "eggbox", 11: "glue", 12: "holepuncher"}


def sample_surface(mesh: Mesh, n: int, rng: np.random.Generator) -> np.ndarray:
    """n area-weighted uniform surface samples [n,3] (mm)."""
    areas = mesh.face_areas()
    if len(areas) == 0 or areas.sum() <= 0:
        idx = rng.integers(0, len(mesh.vertices), n)
        return mesh.vertices[idx].astype(np.float32)
    face = rng.choice(len(areas), size=n, p=areas / areas.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s1 = np.sqrt(r1)
    w = np.stack([1 - s1, s1 * (1 - r2), s1 * r2], axis=1)  # barycentric, uniform in the triangle
    tri = mesh.vertices[mesh.faces[face]].astype(np.float64)  # [n,3,3]
    return (w[:, :, None] * tri).sum(1).astype(np.float32)


def farthest_point_sampling(points: np.ndarray, k: int) -> np.ndarray:
    """Indices [k] of a greedy farthest-point subset of points [P,3]; starts farthest from the centroid."""
    pts = points.astype(np.float64)
    first = int(np.argmax(((pts - pts.mean(0)) ** 2).sum(1)))
    chosen = [first]
    d = ((pts - pts[first]) ** 2).sum(1)
    for _ in range(1, k):
        nxt = int(np.argmax(d))
        chosen.append(nxt)
        d = np.minimum(d, ((pts - pts[nxt]) ** 2).sum(1))
    return np.asarray(chosen)


@dataclasses.dataclass(frozen=True)
class ObjectSet:
    """Arrays are float32 in mm. N objects, K keypoints, M model points."""

    obj_ids: list[int]
    names: list[str]
    diameters: np.ndarray        # [N]
    keypoints: np.ndarray        # [N,K,3]
    model_points: np.ndarray     # [N,M,3]
    symmetries: list[np.ndarray]  # N x [S_i,4,4]
    bbox_min: np.ndarray         # [N,3]
    bbox_size: np.ndarray        # [N,3]
    symmetry_info: list[dict] = dataclasses.field(default_factory=list)

    def __len__(self) -> int:
        return len(self.obj_ids)

    def index_of(self, obj_id: int) -> int:
        try:
            return self.obj_ids.index(int(obj_id))
        except ValueError:
            raise KeyError(f"unknown obj_id {obj_id}; known: {self.obj_ids}") from None

    def is_symmetric(self, index: int) -> bool:
        return len(self.symmetries[index]) > 1

    # construction -------------------------------------------------------------------------------
    @classmethod
    def from_meshes(cls, meshes: dict[int, Mesh], infos: dict[int, dict], n_keypoints: int = 64,
                    n_points: int = 1000, names: dict[int, str] | None = None,
                    n_continuous_steps: int = 36, seed: int = 0) -> "ObjectSet":
        ids = sorted(int(i) for i in meshes)
        kps, pts, syms, diam, lo, size, sinfo = [], [], [], [], [], [], []
        for oid in ids:
            mesh, info = meshes[oid], infos.get(oid, {})
            rng = np.random.default_rng(seed + oid)
            dense = sample_surface(mesh, max(20 * n_keypoints, 5000), rng)
            kps.append(dense[farthest_point_sampling(dense, n_keypoints)])
            pts.append(sample_surface(mesh, n_points, rng))
            syms.append(symmetry_transforms(info, n_continuous_steps).astype(np.float32))
            v = mesh.vertices
            vmin, vmax = v.min(0), v.max(0)
            lo.append([info.get("min_x", vmin[0]), info.get("min_y", vmin[1]), info.get("min_z", vmin[2])])
            size.append([info.get("size_x", vmax[0] - vmin[0]), info.get("size_y", vmax[1] - vmin[1]),
                         info.get("size_z", vmax[2] - vmin[2])])
            if "diameter" in info:
                diam.append(float(info["diameter"]))
            else:
                diam.append(_diameter(v))
            sinfo.append({k: info[k] for k in ("symmetries_discrete", "symmetries_continuous") if k in info})
        names = names or {}
        return cls(
            obj_ids=ids,
            names=[names.get(i, f"obj_{i:06d}") for i in ids],
            diameters=np.asarray(diam, np.float32),
            keypoints=np.stack(kps).astype(np.float32),
            model_points=np.stack(pts).astype(np.float32),
            symmetries=syms,
            bbox_min=np.asarray(lo, np.float32),
            bbox_size=np.asarray(size, np.float32),
            symmetry_info=sinfo,
        )

    @classmethod
    def from_bop_models(cls, models_dir: str | Path, n_keypoints: int = 64, n_points: int = 1000,
                        names: dict[int, str] | None = None, obj_ids: list[int] | None = None,
                        **kw) -> "ObjectSet":
        models_dir = Path(models_dir)
        info_path = models_dir / "models_info.json"
        if not info_path.exists():
            raise FileNotFoundError(f"{info_path} not found (a BOP models folder needs models_info.json)")
        infos = {int(k): v for k, v in json.loads(info_path.read_text()).items()}
        ids = sorted(infos) if obj_ids is None else [int(i) for i in obj_ids]
        meshes = {}
        for oid in ids:
            p = models_dir / f"obj_{oid:06d}.ply"
            if not p.exists():
                raise FileNotFoundError(f"{p} not found")
            meshes[oid] = read_ply(p)
        if names is None and set(ids) <= set(LMO_NAMES):
            names = LMO_NAMES
        return cls.from_meshes(meshes, infos, n_keypoints, n_points, names, **kw)

    # serialisation ------------------------------------------------------------------------------
    def to_dict(self) -> tuple[dict, dict[str, np.ndarray]]:
        """(JSON-able metadata, named float32 arrays) for a checkpoint."""
        meta = {"obj_ids": self.obj_ids, "names": self.names, "symmetry_info": self.symmetry_info,
                "n_symmetries": [int(len(s)) for s in self.symmetries]}
        arrays = {"diameters": self.diameters, "keypoints": self.keypoints, "model_points": self.model_points,
                  "bbox_min": self.bbox_min, "bbox_size": self.bbox_size,
                  "symmetries": np.concatenate(self.symmetries, 0)}
        return meta, {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in arrays.items()}

    @classmethod
    def from_dict(cls, meta: dict, arrays: dict[str, np.ndarray]) -> "ObjectSet":
        splits = np.cumsum(meta["n_symmetries"])[:-1]
        return cls(
            obj_ids=[int(i) for i in meta["obj_ids"]],
            names=list(meta["names"]),
            diameters=np.asarray(arrays["diameters"], np.float32),
            keypoints=np.asarray(arrays["keypoints"], np.float32),
            model_points=np.asarray(arrays["model_points"], np.float32),
            symmetries=[np.asarray(s, np.float32) for s in np.split(np.asarray(arrays["symmetries"]), splits)],
            bbox_min=np.asarray(arrays["bbox_min"], np.float32),
            bbox_size=np.asarray(arrays["bbox_size"], np.float32),
            symmetry_info=list(meta.get("symmetry_info", [])),
        )


def _diameter(v: np.ndarray) -> float:
    """Max pairwise vertex distance (exact on up to 4000 vertices, hull-free subsample beyond)."""
    pts = v.astype(np.float64)
    if len(pts) > 4000:
        pts = pts[np.random.default_rng(0).choice(len(pts), 4000, replace=False)]
    best = 0.0
    for i in range(0, len(pts), 512):
        d = ((pts[i:i + 512, None] - pts[None]) ** 2).sum(-1)
        best = max(best, float(d.max()))
    return math.sqrt(best)


def procedural_object_set(n_keypoints: int = 64, n_points: int = 1000, **kw) -> ObjectSet:
    """The built-in procedural object set (no external data needed)."""
    from crt6d.model.data.procedural import procedural_objects

    meshes, infos = procedural_objects()
    return ObjectSet.from_meshes(meshes, infos, n_keypoints, n_points, **kw)


def cube_object_set(n_keypoints: int = 64, side: float = 100.0) -> ObjectSet:
    """One cube of ``side`` mm: a stand-in for measuring the network (FLOPs and speed do not depend on
    the object)."""
    h = side / 2
    v = np.array([[x, y, z] for x in (-h, h) for y in (-h, h) for z in (-h, h)], np.float32)
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return ObjectSet.from_meshes({1: Mesh(v, f)}, {}, n_keypoints=n_keypoints, n_points=100)
