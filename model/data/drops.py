"""Recorded physics drops: run pybullet once on one machine, render the scenes on another.

pybullet ships no wheels for every Python (none for 3.12, the Python of many GPU images), while the rest
of ``crt6d synth`` needs only moderngl. ``crt6d synth --record-drops DIR`` runs each scene's drop (and
nothing else: no EGL context, no images) and writes ``DIR/NNNNNN.json``; ``crt6d synth --drops DIR``
renders the same scenes from those files without pybullet, and writes the same dataset that a run with
pybullet would write on that machine: the file holds the resting poses and the state of the scene's
random generator just after the drop, so every later draw (table, walls, cameras, lights) is the same.

A file also holds a signature of the drop's input (body vertex counts and sums, spread, upright flags).
Replaying a file whose signature differs (other models, seed, options, or photo folder where it changes
the distractors) is refused with an error that names the scene.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from crt6d.model.data.physics import drop_objects

__all__ = ["DropRecorded", "NullRenderer", "drop_path", "recording_drop", "replaying_drop", "signature"]

DropFn = Callable[..., list[np.ndarray]]
FORMAT = 1


class DropRecorded(Exception):
    """Raised by a recording drop once its file is written: the scene needs nothing more."""


class NullRenderer:
    """Stands in for the renderer while only drops are recorded (``build_scene`` uploads meshes and
    textures before the drop; they are not needed)."""

    def add_mesh(self, *args, **kwargs) -> None:
        pass

    def add_texture(self, *args, **kwargs) -> None:
        pass


def drop_path(folder: str | Path, scene_id: int) -> Path:
    return Path(folder) / f"{scene_id:06d}.json"


def signature(vertex_sets: Sequence[np.ndarray], spread: float, upright: Sequence[bool] | None) -> dict:
    """What a drop's outcome depends on, besides the generator: compared exactly on replay."""
    return {"vertex_counts": [int(len(v)) for v in vertex_sets],
            "vertex_sums": [round(float(np.asarray(v, np.float64).sum()), 3) for v in vertex_sets],
            "spread": round(float(spread), 6),
            "upright": None if upright is None else [bool(u) for u in upright]}


def recording_drop(path: Path, scene_id: int) -> DropFn:
    """A drop function that runs pybullet, writes ``path`` and raises :class:`DropRecorded`."""

    def drop(vertex_sets, rng: np.random.Generator, spread: float, upright=None) -> list[np.ndarray]:
        poses = drop_objects(vertex_sets, rng, spread=spread, upright=upright)
        record = {"format": FORMAT, "scene_id": int(scene_id),
                  "signature": signature(vertex_sets, spread, upright),
                  "poses": [[float(x) for x in np.asarray(P, np.float64).ravel()] for P in poses],
                  "rng_state": rng.bit_generator.state}
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(record))
        tmp.replace(path)
        raise DropRecorded(str(path))

    return drop


def replaying_drop(path: Path, scene_id: int) -> DropFn:
    """A drop function that returns the poses recorded in ``path`` and restores the generator's state."""

    def drop(vertex_sets, rng: np.random.Generator, spread: float, upright=None) -> list[np.ndarray]:
        if not path.is_file():
            raise FileNotFoundError(f"no recorded drop for scene {scene_id}: {path} is missing "
                                    "(record it with crt6d synth --record-drops)")
        record = json.loads(path.read_text())
        if record.get("format") != FORMAT or record.get("scene_id") != scene_id:
            raise ValueError(f"{path}: not a recorded drop of scene {scene_id}")
        if record["signature"] != signature(vertex_sets, spread, upright):
            raise ValueError(f"{path}: the drop of scene {scene_id} was recorded for other bodies or options "
                             "(models, seed, --upright-fraction or --backgrounds differ)")
        state = record["rng_state"]
        if state.get("bit_generator") != type(rng.bit_generator).__name__:
            raise ValueError(f"{path}: recorded with a {state.get('bit_generator')} generator")
        rng.bit_generator.state = state
        return [np.asarray(p, np.float64).reshape(4, 4) for p in record["poses"]]

    return drop
