"""Checkpoints: one safetensors file holding the weights, the model config, the object set and a
format version — everything needed to serve without meshes. Loading never unpickles
(safetensors only), so a checkpoint from an untrusted source cannot run code.

Layout: tensors ``model.<state_dict key>`` and ``objects.<array>``; string metadata
``crt6d_format`` (= FORMAT_VERSION), ``config`` (ModelConfig JSON), ``objects`` (ids, names,
symmetry info JSON) and ``extra`` (free JSON: training step, data, metrics).

Optional verification head (:mod:`crt6d.model.verifier`): tensors ``verifier.<state_dict key>`` and the
metadata ``verifier`` (its VerifierConfig JSON). It is not part of the pose network's state dict, so a
checkpoint with it fine-tunes and averages like one without; a checkpoint without it loads with
``Loaded.verifier = None`` (no confidences). :func:`with_verifier` adds a head to a checkpoint without
touching any other tensor (the poses it serves stay bit-identical).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load as load_bytes, save_file
from safetensors import safe_open

from crt6d.model.config import ModelConfig, get_preset
from crt6d.model.network import CRT6D, build_model
from crt6d.model.objects import ObjectSet
from crt6d.model.verifier import VerifierHead

FORMAT_VERSION = "1"
_ASSETS = Path(__file__).resolve().parent / "assets"


def file_sha256(path: str | os.PathLike) -> str:
    """The SHA-256 of a file's bytes (hex), read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def default_checkpoint_path() -> Path:
    """The bundled default model (8 LM-O objects)."""
    return _ASSETS / "default.safetensors"


@dataclasses.dataclass
class Loaded:
    model: CRT6D
    config: ModelConfig
    objects: ObjectSet
    meta: dict
    verifier: VerifierHead | None = None


def save_checkpoint(path: str | Path, model: CRT6D, config: ModelConfig, objects: ObjectSet,
                    extra: dict | None = None, half: bool = False, verifier: VerifierHead | None = None) -> Path:
    """Write a checkpoint atomically (tmp file + rename). ``half`` stores float weights as bf16;
    ``verifier``: a verification head to store with it (kept in float32)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors = {}
    for k, v in model.state_dict().items():
        v = v.detach().cpu()
        if half and v.is_floating_point() and k not in ("keypoints", "diameters"):
            v = v.to(torch.bfloat16)
        tensors[f"model.{k}"] = v.clone().contiguous()
    obj_meta, arrays = objects.to_dict()
    for k, a in arrays.items():
        tensors[f"objects.{k}"] = torch.from_numpy(a.copy())
    meta = {"crt6d_format": FORMAT_VERSION, "config": config.model_dump_json(),
            "objects": json.dumps(obj_meta), "extra": json.dumps(extra or {})}
    if verifier is not None:
        tensors.update({f"verifier.{k}": v.detach().cpu().float().clone().contiguous()
                        for k, v in verifier.state_dict().items()})
        meta["verifier"] = verifier.to_json()
    tmp = path.with_name(path.name + ".tmp")
    save_file(tensors, str(tmp), metadata=meta)
    os.replace(tmp, path)
    return path


def read_tensors(path: str | Path) -> dict[str, torch.Tensor]:
    """All tensors of a checkpoint, in memory of their own. ``safetensors.torch.load_file`` maps the
    file, and tensors that are never written stay backed by its pages: a checkpoint file overwritten
    in place (``cp new.safetensors model.safetensors``) would then change a model that is being served
    or trained from it. Reading the bytes once costs a copy of the file's size and nothing else."""
    return load_bytes(Path(path).read_bytes())


def read_metadata(path: str | Path) -> dict:
    """The string metadata of a checkpoint, without loading tensors."""
    with safe_open(str(path), framework="pt") as f:
        return dict(f.metadata() or {})


def load_checkpoint(path: str | Path, device: str | torch.device = "cpu") -> Loaded:
    """Load a checkpoint into an eval-mode model on ``device``."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint {path} not found")
    meta = read_metadata(path)
    if meta.get("crt6d_format") != FORMAT_VERSION:
        raise ValueError(f"{path}: unsupported checkpoint format {meta.get('crt6d_format')!r} "
                         f"(this version reads {FORMAT_VERSION!r})")
    tensors = read_tensors(path)
    config = ModelConfig.from_stored_json(meta["config"])
    arrays = {k[len("objects."):]: v.float().numpy() for k, v in tensors.items() if k.startswith("objects.")}
    objects = ObjectSet.from_dict(json.loads(meta["objects"]), arrays)
    config = config.model_copy(update={"pretrained_backbone": None})
    model = build_model(config, objects)
    state = {k[len("model."):]: v.float() if v.is_floating_point() else v
             for k, v in tensors.items() if k.startswith("model.")}
    model.load_state_dict(state, strict=True)
    model.to(device).eval()
    verifier = None
    if meta.get("verifier"):
        vstate = {k[len("verifier."):]: v for k, v in tensors.items() if k.startswith("verifier.")}
        try:
            verifier = VerifierHead.from_state(meta["verifier"], vstate).to(device)
        except (ValueError, RuntimeError) as e:
            raise ValueError(f"{path}: its verification head does not load ({e})") from None
        vc = verifier.config
        if (vc.n_iterations, vc.n_objects, vc.d_model) != (config.n_refiners, len(objects), config.d_model):
            raise ValueError(f"{path}: its verification head was made for {vc.n_iterations} iterations, "
                             f"{vc.n_objects} objects and d_model {vc.d_model}, not this network's "
                             f"{config.n_refiners} / {len(objects)} / {config.d_model}")
    extra = json.loads(meta.get("extra", "{}"))
    return Loaded(model=model, config=config, objects=objects, meta={"format": meta["crt6d_format"], **extra},
                  verifier=verifier)


def with_verifier(src: str | Path, dst: str | Path, verifier: VerifierHead | None,
                  extra_update: dict | None = None) -> Path:
    """Copy checkpoint ``src`` to ``dst`` with ``verifier`` as its verification head (None: without one);
    every other tensor is copied as stored (same dtype, same bytes), so the poses do not change.
    ``extra_update`` is merged into the ``extra`` metadata."""
    src, dst = Path(src), Path(dst)
    meta = read_metadata(src)
    tensors = {k: v for k, v in read_tensors(src).items() if not k.startswith("verifier.")}
    meta.pop("verifier", None)
    if verifier is not None:
        tensors.update({f"verifier.{k}": v.detach().cpu().float().clone().contiguous()
                        for k, v in verifier.state_dict().items()})
        meta["verifier"] = verifier.to_json()
    if extra_update:
        extra = json.loads(meta.get("extra", "{}"))
        extra.update(extra_update)
        meta["extra"] = json.dumps(extra)
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(dst.name + ".tmp")
    save_file(tensors, str(tmp), metadata=meta)
    os.replace(tmp, dst)
    return dst


_LATER_REFINER = re.compile(r"^refiners\.([1-9][0-9]*)\.")


def first_refiner_only(state: dict) -> dict:
    """A state dict without the refiners after the first (``refiners.1.*``, ...): the weights a model with
    ``share_refiners`` takes from one with a refiner per iteration."""
    return {k: v for k, v in state.items() if not _LATER_REFINER.match(k)}


def tie_refiners(loaded: Loaded, restart_query: bool = True) -> Loaded:
    """The same network with refiner 1 run at every iteration (``share_refiners``; ``restart_query``: each
    iteration starts from the initial queries). Refiners 2..N of ``loaded`` are dropped."""
    config = loaded.config.with_overrides(share_refiners=True, restart_query=restart_query)
    model = build_model(config, loaded.objects)
    model.load_state_dict(first_refiner_only(loaded.model.state_dict()), strict=True)
    model.to(next(loaded.model.parameters()).device).eval()
    return Loaded(model=model, config=config, objects=loaded.objects, meta=dict(loaded.meta))


def make_random_checkpoint(path: str | Path, preset: str = "cpu", objects: ObjectSet | None = None,
                           seed: int = 0, **overrides) -> Path:
    """A random-weight checkpoint (for tests and for serving before a trained model exists).

    ``objects`` defaults to the built-in procedural set with the preset's keypoint count.
    """
    config = get_preset(preset, **overrides)
    if objects is None:
        from crt6d.model.objects import procedural_object_set

        objects = procedural_object_set(n_keypoints=config.n_keypoints, n_points=500)
    torch.manual_seed(seed)
    model = build_model(config, objects)
    return save_checkpoint(path, model, config, objects, extra={"random_weights": True, "preset": preset})
