"""Triangle meshes and PLY input/output (ASCII and binary little-endian).

A :class:`Mesh` holds vertices in millimetres (BOP convention), triangular faces, and optional
per-vertex colours (uint8 RGB) and normals. Only the subset of PLY that BOP models use is supported:
one ``vertex`` element with float x/y/z (+ optional nx/ny/nz, red/green/blue[/alpha], texture coords
which are ignored) and one ``face`` element with a ``list`` property of vertex indices (polygons are
fan-triangulated).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


@dataclasses.dataclass
class Mesh:
    """vertices [V,3] float32 mm; faces [F,3] int32; colors [V,3] uint8 or None; normals [V,3] or None."""

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray | None = None
    normals: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.vertices = np.ascontiguousarray(self.vertices, dtype=np.float32).reshape(-1, 3)
        self.faces = np.ascontiguousarray(self.faces, dtype=np.int32).reshape(-1, 3)
        if self.colors is not None:
            self.colors = np.ascontiguousarray(self.colors, dtype=np.uint8).reshape(-1, 3)
        if self.normals is not None:
            self.normals = np.ascontiguousarray(self.normals, dtype=np.float32).reshape(-1, 3)
        if len(self.faces) and (self.faces.min() < 0 or self.faces.max() >= len(self.vertices)):
            raise ValueError("mesh faces index vertices out of range")

    def face_areas(self) -> np.ndarray:
        """[F] triangle areas in mm^2."""
        v = self.vertices.astype(np.float64)
        a, b, c = v[self.faces[:, 0]], v[self.faces[:, 1]], v[self.faces[:, 2]]
        return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def _parse_header(f) -> tuple[str, list[dict]]:
    if f.readline().strip() != b"ply":
        raise ValueError("not a PLY file")
    fmt = None
    elements: list[dict] = []
    while True:
        line = f.readline()
        if not line:
            raise ValueError("PLY header has no end_header")
        tok = line.decode("ascii", "replace").split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        if tok[0] == "format":
            fmt = tok[1]
        elif tok[0] == "element":
            elements.append({"name": tok[1], "count": int(tok[2]), "props": []})
        elif tok[0] == "property":
            if tok[1] == "list":
                elements[-1]["props"].append((tok[4], "list", _PLY_TYPES[tok[2]], _PLY_TYPES[tok[3]]))
            else:
                elements[-1]["props"].append((tok[2], _PLY_TYPES[tok[1]], None, None))
        elif tok[0] == "end_header":
            break
    if fmt not in ("ascii", "binary_little_endian"):
        raise ValueError(f"unsupported PLY format {fmt!r}")
    return fmt, elements


def _triangulate(polys: list[np.ndarray]) -> np.ndarray:
    tris = []
    for p in polys:
        for i in range(1, len(p) - 1):
            tris.append((p[0], p[i], p[i + 1]))
    return np.asarray(tris, dtype=np.int32).reshape(-1, 3)


def read_ply(path: str | Path) -> Mesh:
    """Read a BOP-style PLY model (units as stored, BOP: mm)."""
    with open(path, "rb") as f:
        fmt, elements = _parse_header(f)
        data: dict[str, dict[str, np.ndarray]] = {}
        if fmt == "ascii":
            rest = f.read().decode("ascii").split()
            pos = 0
            for el in elements:
                cols: dict[str, list] = {p[0]: [] for p in el["props"]}
                simple = all(p[1] != "list" for p in el["props"])
                n_props = len(el["props"])
                if simple:
                    arr = np.asarray(rest[pos:pos + el["count"] * n_props], dtype=np.float64)
                    arr = arr.reshape(el["count"], n_props)
                    pos += el["count"] * n_props
                    data[el["name"]] = {p[0]: arr[:, i] for i, p in enumerate(el["props"])}
                    continue
                for _ in range(el["count"]):
                    for name, kind, _, _ in el["props"]:
                        if kind == "list":
                            n = int(rest[pos]); pos += 1
                            cols[name].append(np.asarray(rest[pos:pos + n], dtype=np.int64)); pos += n
                        else:
                            cols[name].append(float(rest[pos])); pos += 1
                data[el["name"]] = cols  # type: ignore[assignment]
        else:
            buf = f.read()
            pos = 0
            for el in elements:
                if all(p[1] != "list" for p in el["props"]):
                    dt = np.dtype([(p[0], "<" + p[1]) for p in el["props"]])
                    arr = np.frombuffer(buf, dtype=dt, count=el["count"], offset=pos)
                    pos += dt.itemsize * el["count"]
                    data[el["name"]] = {p[0]: arr[p[0]] for p in el["props"]}
                    continue
                props = el["props"]
                if len(props) == 1 and props[0][1] == "list":
                    # fast path: triangles only (count byte(s) == 3 everywhere)
                    _, _, cnt_t, item_t = props[0]
                    dt = np.dtype([("n", "<" + cnt_t), ("i", "<" + item_t, (3,))])
                    if pos + dt.itemsize * el["count"] <= len(buf):
                        arr = np.frombuffer(buf, dtype=dt, count=el["count"], offset=pos)
                        if np.all(arr["n"] == 3):
                            pos += dt.itemsize * el["count"]
                            data[el["name"]] = {props[0][0]: arr["i"].astype(np.int64)}
                            continue
                cols = {p[0]: [] for p in el["props"]}
                for _ in range(el["count"]):
                    for name, kind, cnt_t, item_t in el["props"]:
                        if kind == "list":
                            cdt = np.dtype("<" + cnt_t)
                            n = int(np.frombuffer(buf, cdt, 1, pos)[0]); pos += cdt.itemsize
                            idt = np.dtype("<" + item_t)
                            cols[name].append(np.frombuffer(buf, idt, n, pos).astype(np.int64)); pos += idt.itemsize * n
                        else:
                            vdt = np.dtype("<" + kind)
                            cols[name].append(np.frombuffer(buf, vdt, 1, pos)[0]); pos += vdt.itemsize
                data[el["name"]] = cols  # type: ignore[assignment]
    v = data.get("vertex")
    if v is None:
        raise ValueError(f"{path}: no vertex element")
    verts = np.stack([np.asarray(v["x"]), np.asarray(v["y"]), np.asarray(v["z"])], axis=1)
    normals = colors = None
    if all(k in v for k in ("nx", "ny", "nz")):
        normals = np.stack([np.asarray(v["nx"]), np.asarray(v["ny"]), np.asarray(v["nz"])], axis=1)
    if all(k in v for k in ("red", "green", "blue")):
        colors = np.stack([np.asarray(v["red"]), np.asarray(v["green"]), np.asarray(v["blue"])], axis=1)
    faces = np.zeros((0, 3), np.int32)
    fe = data.get("face")
    if fe is not None:
        key = "vertex_indices" if "vertex_indices" in fe else ("vertex_index" if "vertex_index" in fe else None)
        if key is not None:
            polys = fe[key]
            if len(polys) and all(len(p) == 3 for p in polys):
                faces = np.asarray(np.stack(polys), dtype=np.int32)
            else:
                faces = _triangulate(list(polys))
    return Mesh(verts, faces, colors, normals)


def write_ply(path: str | Path, mesh: Mesh, binary: bool = True) -> None:
    """Write ``mesh`` as PLY (binary little-endian by default) with normals and colours when present."""
    v = mesh.vertices
    header = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0",
              f"element vertex {len(v)}", "property float x", "property float y", "property float z"]
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if mesh.normals is not None:
        header += ["property float nx", "property float ny", "property float nz"]
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if mesh.colors is not None:
        header += ["property uchar red", "property uchar green", "property uchar blue"]
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    header += [f"element face {len(mesh.faces)}", "property list uchar int vertex_indices", "end_header"]
    rec = np.zeros(len(v), dtype=np.dtype(fields))
    rec["x"], rec["y"], rec["z"] = v[:, 0], v[:, 1], v[:, 2]
    if mesh.normals is not None:
        rec["nx"], rec["ny"], rec["nz"] = mesh.normals.T
    if mesh.colors is not None:
        rec["red"], rec["green"], rec["blue"] = mesh.colors.T
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        if binary:
            f.write(rec.tobytes())
            fr = np.zeros(len(mesh.faces), dtype=np.dtype([("n", "u1"), ("i", "<i4", (3,))]))
            fr["n"] = 3
            fr["i"] = mesh.faces
            f.write(fr.tobytes())
        else:
            lines = []
            for r in rec:
                lines.append(" ".join(str(r[name]) for name, _ in fields))
            lines += [f"3 {a} {b} {c}" for a, b, c in mesh.faces]
            f.write(("\n".join(lines) + "\n").encode("ascii"))
