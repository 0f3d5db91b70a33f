"""File loaders and shared options of the ``crt6d predict`` / ``crt6d stream`` commands (no torch).

Camera files (``--camera``): ``{"fx","fy","cx","cy"}`` (extra keys such as width/height ignored),
``{"K": [9] | [[3],[3],[3]]}``, ``{"cam_K": [9]}``, or a BOP ``scene_camera.json`` (``{"<im_id>":
{"cam_K": ...}}``; the entry of the frame's image id is used, else the first).

Detection files (``--detections``): a list ``[{obj_id, bbox, score?, initial_pose?}]``, ``{"detections":
[...]}``, a full REST request body (its ``detections``), a mapping ``{"<frame stem or index>": [...]}``
for streams, or a BOP ``scene_gt_info.json`` (obj ids from the ``scene_gt.json`` beside it; boxes =
``bbox_visib`` of instances at least 10% visible).
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

from ._config import RetryPolicy, Timeout, TLSConfig
from .types import Camera, Detection

MIN_VISIB_FRACT = 0.1


def load_json(path: str | Path) -> Any:
    try:
        return json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise SystemExit(f"crt6d: cannot read {path}: {e}") from None


def camera_from_json(data: Any, key: str | None = None) -> Camera:
    if isinstance(data, dict) and any(k in data for k in ("fx", "K", "k", "cam_K")):
        return Camera.from_dict(data)
    if isinstance(data, dict) and data and all(isinstance(v, dict) for v in data.values()):
        entry = data.get(key) if key is not None else None
        if entry is None and key is not None and key.isdigit():
            entry = data.get(str(int(key)))
        if entry is None:
            entry = next(iter(data.values()))
        return Camera.from_dict(entry)
    raise SystemExit("crt6d: camera file needs fx, fy, cx, cy or K[9] (or BOP cam_K)")


def load_camera(path: str | Path, key: str | None = None) -> Camera:
    return camera_from_json(load_json(path), key)


def _bop_detections(info_path: Path) -> dict[str, list[Detection]]:
    info = load_json(info_path)
    gt_path = info_path.with_name("scene_gt.json")
    gt = load_json(gt_path) if gt_path.exists() else {}
    out: dict[str, list[Detection]] = {}
    for im_id, entries in info.items():
        dets = []
        for k, e in enumerate(entries):
            bbox = e.get("bbox_visib") or e.get("bbox_obj")
            if not bbox or bbox[2] <= 0 or bbox[3] <= 0 or e.get("visib_fract", 1.0) < MIN_VISIB_FRACT:
                continue
            obj_id = gt.get(im_id, [{}] * (k + 1))[k].get("obj_id") if gt else e.get("obj_id")
            if obj_id is None:
                raise SystemExit(f"crt6d: {info_path}: no obj_id (scene_gt.json missing beside it)")
            dets.append(Detection(obj_id=int(obj_id), bbox=bbox))
        out[str(int(im_id))] = dets
    return out


def load_detection_table(path: str | Path) -> list[Detection] | dict[str, list[Detection]]:
    """One list for every frame, or a mapping from frame key (stem / index) to its detections."""
    p = Path(path)
    if p.is_dir():
        return {f.stem: _dets(load_json(f)) for f in sorted(p.glob("*.json"))}
    if p.name.endswith("scene_gt_info.json"):
        return _bop_detections(p)
    data = load_json(p)
    if isinstance(data, dict) and "detections" not in data and data and all(
        isinstance(v, (list, dict)) for v in data.values()
    ):
        return {str(k): _dets(v) for k, v in data.items()}
    return _dets(data)


def _dets(data: Any) -> list[Detection]:
    if isinstance(data, dict):
        data = data.get("detections", [])
    try:
        return [Detection.from_dict(d) for d in data]
    except (KeyError, TypeError, ValueError) as e:
        raise SystemExit(f"crt6d: bad detections: {e}") from None


def detections_for(table: list[Detection] | dict[str, list[Detection]], stem: str, index: int) -> list[Detection]:
    if isinstance(table, list):
        return table
    for key in (stem, str(index), stem.lstrip("0") or "0"):
        if key in table:
            return table[key]
    try:
        return table.get(str(int(stem)), [])
    except ValueError:
        return []


# ------------------------------------------------------------------------------------ shared options
def add_connection_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("connection")
    g.add_argument("--timeout", type=float, default=30.0, help="seconds per call, retries included (default 30)")
    g.add_argument("--retries", type=int, default=4, help="attempts on UNAVAILABLE / 429 / 503 (default 4)")
    g.add_argument("--ca", metavar="PEM", help="CA bundle to verify the server (https:// / grpcs://)")
    g.add_argument("--cert", metavar="PEM", help="client certificate (mutual TLS)")
    g.add_argument("--key", metavar="PEM", help="client private key (mutual TLS)")
    g.add_argument("--insecure", action="store_true", help="REST only: do not verify the server certificate")
    g.add_argument("--token", default=None,
                   help="bearer token for a server started with --auth-token-file (default: $CRT6D_TOKEN)")


def client_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    tls = None
    if args.ca or args.cert or args.key or args.insecure:
        try:
            tls = TLSConfig(root_certs=args.ca, client_cert=args.cert, client_key=args.key, insecure=args.insecure)
        except ValueError as e:
            raise SystemExit(f"crt6d: {e}") from None
    return {
        "timeout": Timeout(request=args.timeout),
        "retry": RetryPolicy(max_attempts=max(1, args.retries)),
        "tls": tls,
        "token": getattr(args, "token", None) or os.environ.get("CRT6D_TOKEN") or None,
    }
