"""Physically plausible resting poses: drop convex hulls onto a plane with pybullet (headless).

World frame: z up, the table is the plane z = 0, units mm at this interface (pybullet runs in metres
so its default collision margins and gravity behave). pybullet cannot read PLY, so every body is a
convex hull built from a vertex array; concave objects (mugs) therefore rest on their hull, which is
plausible for dropping onto a table. Bodies are centred on their bounding-box centre for pybullet and
the returned pose maps the ORIGINAL model coordinates to the world.

Each call opens its own DIRECT connection (no state shared between scenes) and sets
``deterministicOverlappingPairs``, so equal inputs and seed give equal poses.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from crt6d.model.symmetry import axis_angle_matrix

__all__ = ["drop_objects", "hull_points", "random_rotation", "upright_rotation"]

_MM = 1e-3  # mm -> m


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniformly distributed rotation matrix (normalised Gaussian quaternion)."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return _quat_to_matrix(q)


def upright_rotation(rng: np.random.Generator, max_tilt_deg: float) -> np.ndarray:
    """Model +z within ``max_tilt_deg`` of world +z (uniform tilt angle and axis), uniform yaw."""
    yaw = rng.uniform(0, 2 * np.pi)
    tilt, axis_angle = math.radians(rng.uniform(0, max_tilt_deg)), rng.uniform(0, 2 * np.pi)
    tilt_axis = (math.cos(axis_angle), math.sin(axis_angle), 0.0)
    return axis_angle_matrix(tilt_axis, tilt) @ axis_angle_matrix((0.0, 0.0, 1.0), yaw)


def _quat_to_matrix(q: Sequence[float]) -> np.ndarray:
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _matrix_to_quat(R: np.ndarray) -> list[float]:
    """Rotation matrix -> (x, y, z, w)."""
    tr = np.trace(R)
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        w, x, y, z = 0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        w, x, y, z = (R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        w, x, y, z = (R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s
    else:
        s = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        w, x, y, z = (R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s
    return [x, y, z, w]


def hull_points(vertices: np.ndarray, max_points: int = 256) -> np.ndarray:
    """Convex-hull vertices of a point set (mm), thinned deterministically to at most ``max_points``."""
    v = np.asarray(vertices, np.float64)
    try:
        from scipy.spatial import ConvexHull

        v = v[np.sort(ConvexHull(v).vertices)]
    except Exception:  # flat/degenerate input or no scipy: let pybullet hull everything
        pass
    if len(v) > max_points:
        v = v[np.linspace(0, len(v) - 1, max_points).round().astype(int)]
    return v


def drop_objects(vertex_sets: Sequence[np.ndarray], rng: np.random.Generator, spread: float = 150.0,
                 gap: float = 10.0, max_seconds: float = 3.0, densities: Sequence[float] | None = None,
                 friction_range: tuple[float, float] = (0.4, 0.9), upright: Sequence[bool] | None = None,
                 max_tilt_deg: float = 10.0) -> list[np.ndarray]:
    """Drop bodies (model-frame vertex arrays, mm) onto the plane z = 0; -> model->world 4x4 poses (mm).

    Bodies start at random orientations (those with ``upright[i]`` True: model +z up, random yaw, tilted
    by at most ``max_tilt_deg``), xy uniform in a disc of radius ``spread`` (mm) and stacked in height
    (each one ``gap`` mm above the previous body's bounding sphere), then fall until everything rests (or
    ``max_seconds`` simulated); an upright body that cannot stand falls over. ``densities`` in g/cm^3
    (default 1).
    """
    import pybullet as pb

    cid = pb.connect(pb.DIRECT)
    try:
        pb.setPhysicsEngineParameter(deterministicOverlappingPairs=1, physicsClientId=cid)
        pb.setGravity(0, 0, -9.81, physicsClientId=cid)
        dt = 1.0 / 240.0
        pb.setTimeStep(dt, physicsClientId=cid)
        plane = pb.createCollisionShape(pb.GEOM_PLANE, physicsClientId=cid)
        ground = pb.createMultiBody(0, plane, physicsClientId=cid)
        pb.changeDynamics(ground, -1, lateralFriction=0.8, restitution=0.05, physicsClientId=cid)
        bodies, centres, placed = [], [], []  # placed: (x, y, z, radius) in m
        for i, verts in enumerate(vertex_sets):
            pts = hull_points(verts)
            c = 0.5 * (pts.min(0) + pts.max(0))
            local = (pts - c) * _MM
            radius = float(np.linalg.norm(local, axis=1).max())
            try:
                from scipy.spatial import ConvexHull

                volume = ConvexHull(pts).volume  # mm^3
            except Exception:
                volume = float(np.prod(pts.max(0) - pts.min(0)))
            density = 1.0 if densities is None else float(densities[i])
            mass = max(volume * density * 1e-6, 0.01)  # g/cm^3 = 1e-6 kg/mm^3
            shape = pb.createCollisionShape(pb.GEOM_MESH, vertices=local.tolist(), physicsClientId=cid)
            # lowest free spot among a few random xy candidates: bounding spheres must not overlap
            best = None
            for _ in range(8):
                ang = rng.uniform(0, 2 * np.pi)
                rad = spread * _MM * math.sqrt(rng.uniform())
                x, y = rad * math.cos(ang), rad * math.sin(ang)
                z = radius + gap * _MM
                for px, py, pz, pr in placed:
                    d_xy = math.hypot(x - px, y - py)
                    if d_xy < radius + pr:
                        z = max(z, pz + math.sqrt((radius + pr) ** 2 - d_xy ** 2) + gap * _MM)
                if best is None or z < best[2]:
                    best = (x, y, z)
            pos = list(best)
            placed.append((*best, radius))
            R0 = upright_rotation(rng, max_tilt_deg) if upright is not None and upright[i] else random_rotation(rng)
            quat = _matrix_to_quat(R0)
            body = pb.createMultiBody(mass, shape, basePosition=pos, baseOrientation=quat, physicsClientId=cid)
            pb.changeDynamics(body, -1, lateralFriction=float(rng.uniform(*friction_range)),
                              rollingFriction=0.002, spinningFriction=0.002, restitution=0.05,
                              linearDamping=0.3, angularDamping=0.4, physicsClientId=cid)
            bodies.append(body)
            centres.append(c)
        for step in range(int(max_seconds / dt)):
            pb.stepSimulation(physicsClientId=cid)
            if step % 24 == 23 and step > 120:
                moving = False
                for b in bodies:
                    lin, angv = pb.getBaseVelocity(b, physicsClientId=cid)
                    if np.linalg.norm(lin) > 0.01 or np.linalg.norm(angv) > 0.15:
                        moving = True
                        break
                if not moving:
                    break
        poses = []
        for b, c in zip(bodies, centres):
            p, q = pb.getBasePositionAndOrientation(b, physicsClientId=cid)
            R = _quat_to_matrix(q)
            T = np.eye(4)
            T[:3, :3] = R
            T[:3, 3] = np.asarray(p) / _MM - R @ c
            poses.append(T)
        return poses
    finally:
        pb.disconnect(physicsClientId=cid)
