"""The built-in procedural object set: closed meshes, true and complete symmetry annotations, BOP info."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from crt6d.model.data.mesh import read_ply
from crt6d.model.data.procedural import (PROCEDURAL_NAMES, procedural_objects, rotation_about,
                                         write_procedural_models)

scipy_spatial = pytest.importorskip("scipy.spatial")


@pytest.fixture(scope="module")
def objects():
    return procedural_objects()


def _weld(vertices: np.ndarray, faces: np.ndarray, tol: float = 1e-3):
    """Merge vertices that coincide within ``tol`` mm -> welded face indices."""
    key = np.rint(vertices.astype(np.float64) / tol).astype(np.int64)
    _, inv = np.unique(key, axis=0, return_inverse=True)
    return inv.reshape(-1)[faces]


def _symmetry_error(mesh, R: np.ndarray, t: np.ndarray):
    """(max distance from each transformed vertex to the nearest vertex, colour error per vertex).

    Vertices are matched with their normals (patches duplicate positions along sharp edges, with
    each patch's own colour), so the match is in (position, 10 * normal) space.
    """
    v = mesh.vertices.astype(np.float64)
    n = mesh.normals.astype(np.float64)
    tree = scipy_spatial.cKDTree(np.concatenate([v, 10.0 * n], axis=1))
    dist, idx = tree.query(np.concatenate([v @ R.T + t, 10.0 * n @ R.T], axis=1))
    col = np.abs(mesh.colors.astype(int) - mesh.colors[idx].astype(int)).max(axis=1)
    return float(dist.max()), col


def _discrete(info) -> list[np.ndarray]:
    return [np.asarray(s, np.float64).reshape(4, 4) for s in info.get("symmetries_discrete", [])]


def test_set_is_deterministic_and_sized(objects):
    meshes, infos = objects
    meshes2, infos2 = procedural_objects()
    assert sorted(meshes) == sorted(PROCEDURAL_NAMES) and 4 <= len(meshes) <= 6
    for oid, m in meshes.items():
        np.testing.assert_array_equal(m.vertices, meshes2[oid].vertices)
        np.testing.assert_array_equal(m.colors, meshes2[oid].colors)
        assert infos[oid] == infos2[oid]
        assert 60.0 <= infos[oid]["diameter"] <= 200.0
        assert m.colors is not None and m.normals is not None
        assert len(m.vertices) > 1000, "too coarse for a vertex-colour texture"
        assert len(np.unique(m.colors, axis=0)) > 3, "no texture"
        # centred on the bounding box
        np.testing.assert_allclose(m.vertices.min(0) + m.vertices.max(0), 0.0, atol=1e-3)


def test_meshes_are_closed_and_outward(objects):
    meshes, _ = objects
    for oid, m in meshes.items():
        f = _weld(m.vertices, m.faces)
        assert np.all((f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])), oid
        directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        # each directed edge once and its reverse once: closed, consistently oriented 2-manifold
        _, counts = np.unique(directed, axis=0, return_counts=True)
        assert counts.max() == 1, f"obj {oid}: an edge is used twice in the same direction"
        fwd = {tuple(e) for e in directed}
        assert all((b, a) in fwd for a, b in fwd), f"obj {oid}: open boundary"
        v = m.vertices.astype(np.float64)
        a, b, c = v[m.faces[:, 0]], v[m.faces[:, 1]], v[m.faces[:, 2]]
        volume = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0
        assert volume > 0, f"obj {oid}: faces point inwards"
        # vertex normals agree with the faces they belong to
        fn = np.cross(b - a, c - a)
        fn /= np.linalg.norm(fn, axis=1, keepdims=True)
        agree = np.einsum("ij,ij->i", fn, m.normals[m.faces[:, 0]])
        assert np.mean(agree > 0.5) > 0.99, oid


def test_info_matches_vertices(objects):
    meshes, infos = objects
    for oid, m in meshes.items():
        v = m.vertices.astype(np.float64)
        d = max(float(np.linalg.norm(v[i:i + 512, None] - v[None], axis=-1).max()) for i in range(0, len(v), 512))
        assert infos[oid]["diameter"] == pytest.approx(d, abs=1e-3)
        for k, ax in enumerate("xyz"):
            assert infos[oid][f"min_{ax}"] == pytest.approx(v[:, k].min(), abs=1e-4)
            assert infos[oid][f"size_{ax}"] == pytest.approx(np.ptp(v[:, k]), abs=1e-4)


def test_annotated_symmetries_are_true(objects):
    meshes, infos = objects
    for oid, m in meshes.items():
        for S in _discrete(infos[oid]):
            assert np.allclose(S[3], [0, 0, 0, 1]) and np.allclose(S[:3, :3] @ S[:3, :3].T, np.eye(3), atol=1e-9)
            dist, col = _symmetry_error(m, S[:3, :3], S[:3, 3])
            assert dist < 1e-2, f"obj {oid}: symmetry moves the geometry by {dist} mm"
            assert col.max() <= 2, f"obj {oid}: symmetry changes the texture"
        for sc in infos[oid].get("symmetries_continuous", []):
            axis, offset = np.asarray(sc["axis"], float), np.asarray(sc["offset"], float)
            # the tessellation is 72-fold; the texture must depend on (radius, height) only
            for k in (1, 7, 20, 36, 53):
                R = rotation_about(axis, 2 * math.pi * k / 72)
                dist, col = _symmetry_error(m, R, offset - R @ offset)
                assert dist < 1e-2 and col.max() <= 2, f"obj {oid}: continuous symmetry broken at {k}"


def _implied(info, R: np.ndarray) -> bool:
    for S in [np.eye(4)] + _discrete(info):
        if np.allclose(S[:3, :3], R, atol=1e-6):
            return True
    for sc in info.get("symmetries_continuous", []):
        axis = np.asarray(sc["axis"], float) / np.linalg.norm(sc["axis"])
        if np.allclose(R @ axis, axis, atol=1e-6) and np.linalg.det(R) > 0:
            return True
    return False


def test_no_missing_symmetries(objects):
    """Rotations that keep a primitive's geometry must be broken by its texture unless annotated."""
    meshes, infos = objects
    cands = [rotation_about([0, 0, 1], math.radians(a)) for a in (60, 90, 120, 180, 240, 270, 360 / 64)]
    cands += [rotation_about([1, 0, 0], math.pi), rotation_about([0, 1, 0], math.pi),
              rotation_about([1, 1, 0], math.pi)]
    checked = 0
    for oid, m in meshes.items():
        for R in cands:
            if _implied(infos[oid], R):
                continue
            dist, col = _symmetry_error(m, R, np.zeros(3))
            if dist > 0.5:
                continue  # the geometry alone breaks it
            checked += 1
            assert np.mean(col > 30) > 0.005, f"obj {oid}: an unannotated symmetry keeps the texture"
    assert checked >= 5  # box flips, hexagon 60 deg, bottle/can flips, ...


def test_write_procedural_models(tmp_path, objects):
    meshes, infos = objects
    out = write_procedural_models(tmp_path / "models")
    info = json.loads((out / "models_info.json").read_text())
    assert {int(k) for k in info} == set(meshes)
    for oid, m in meshes.items():
        back = read_ply(out / f"obj_{oid:06d}.ply")
        np.testing.assert_array_equal(back.vertices, m.vertices)
        np.testing.assert_array_equal(back.faces, m.faces)
        np.testing.assert_array_equal(back.colors, m.colors)
        assert info[str(oid)]["diameter"] == pytest.approx(infos[oid]["diameter"])
