"""``crt6d show``: draw the ground truth of one BOP image (3D boxes, axes, FPS keypoints, obj ids).

    crt6d show --data ../shared/lmo/real-dev --scene 2 --image 3 --out gt.png [--models DIR]

``--data`` is a split folder (or a dataset root with ``--split``). Boxes come from ``models_info.json``
(``min_*``/``size_*``); keypoints need the PLYs (``crt6d.model.objects.ObjectSet.from_bop_models``,
FPS on the surface). The models folder defaults to the first of ``DATA/models``, ``DATA/../models``,
``DATA/../models_eval`` that has a ``models_info.json``. Without one only the axes are drawn.
Drawing uses :mod:`crt6d.model.draw` (the primitives the client's overlays use too) (same projection convention as everywhere: OpenCV
camera, pixel centres at integers). No torch is needed.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Mapping
from pathlib import Path

import cv2
import numpy as np

from crt6d.model.draw import box_corners, color_for, draw_axes, draw_box, draw_keypoints, project
from crt6d.model.data.bop import BopDataset, BopImage, ModelInfo, find_models_dir, read_models_info


def draw_ground_truth(image: BopImage, infos: Mapping[int, ModelInfo] | None = None,
                      keypoints: Mapping[int, np.ndarray] | None = None, *, bbox_2d: bool = False,
                      thickness: int = 2) -> np.ndarray:
    """BGR uint8 copy of the image with every GT instance drawn.

    ``infos``: {obj_id: ModelInfo} for 3D boxes and axis lengths; ``keypoints``: {obj_id: [K,3] mm}
    model-frame points drawn as dots; ``bbox_2d``: also the ``bbox_visib`` rectangle (thin). Each
    instance is labelled ``#obj_id`` (+ ``v=visib_fract`` when known) in the object's colour.
    """
    img = np.ascontiguousarray(image.load_rgb()[:, :, ::-1])
    K = image.K
    infos = infos or {}
    keypoints = keypoints or {}
    for inst in image.instances:
        color = color_for(inst.obj_id)
        info = infos.get(inst.obj_id)
        if info is not None:
            uv, z = project(box_corners(info.bbox_min, info.bbox_size), inst.R, inst.t, K)
            draw_box(img, uv, color, thickness, z)
        if inst.obj_id in keypoints:
            kuv, kz = project(keypoints[inst.obj_id], inst.R, inst.t, K)
            draw_keypoints(img, kuv[kz > 0], color, radius=max(1, thickness - 1))
        length = 0.5 * info.diameter if info is not None else 50.0
        draw_axes(img, inst.R, inst.t, K, length, thickness)
        if bbox_2d and inst.bbox_visib is not None:
            x, y, w, h = inst.bbox_visib
            cv2.rectangle(img, (x, y), (x + w, y + h), color, 1, cv2.LINE_AA)
        # label at the top-left of the projected box (or of the origin when there is no box)
        if info is not None and (z > 0).all():
            org = uv.min(0)
        else:
            org = project(np.zeros((1, 3)), inst.R, inst.t, K)[0][0]
        text = f"#{inst.obj_id}" + (f" v={inst.visib_fract:.2f}" if inst.visib_fract is not None else "")
        if np.isfinite(org).all():
            h_img, w_img = img.shape[:2]
            p = (int(np.clip(org[0], 0, w_img - 60)), int(np.clip(org[1] - 4, 12, h_img - 2)))
            cv2.putText(img, text, p, cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
            cv2.putText(img, text, p, cv2.FONT_HERSHEY_SIMPLEX, 0.45, color, 1, cv2.LINE_AA)
    return img


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="crt6d show", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, type=Path, help="BOP split folder (or dataset root with --split)")
    p.add_argument("--split", default=None, help="split folder inside --data (e.g. test, train_pbr)")
    p.add_argument("--scene", required=True, type=int, help="scene id")
    p.add_argument("--image", required=True, type=int, help="image id")
    p.add_argument("--out", required=True, type=Path, help="output image (png/jpg)")
    p.add_argument("--models", type=Path, default=None, help="models folder (default: DATA/models, DATA/../models)")
    p.add_argument("--n-keypoints", type=int, default=64, help="FPS keypoints per object (0: none)")
    p.add_argument("--bbox2d", action="store_true", help="also draw the 2D bbox_visib rectangles")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        ds = BopDataset(args.data, args.split)
        image = ds.image(args.scene, args.image)
        models = find_models_dir(ds.split_root, args.models)
        infos, kps = None, None
        if models is None:
            print(f"crt6d show: no models_info.json near {ds.split_root}; drawing axes only", file=sys.stderr)
        else:
            infos = read_models_info(models)
            ids = sorted({i.obj_id for i in image.instances} & set(infos))
            have_ply = all((models / f"obj_{o:06d}.ply").is_file() for o in ids)
            if args.n_keypoints > 0 and ids and have_ply:
                from crt6d.model.objects import ObjectSet

                objs = ObjectSet.from_bop_models(models, n_keypoints=args.n_keypoints, n_points=10, obj_ids=ids)
                kps = {o: objs.keypoints[objs.index_of(o)] for o in ids}
        out = draw_ground_truth(image, infos, kps, bbox_2d=args.bbox2d)
    except (FileNotFoundError, KeyError, ValueError, OSError) as e:
        print(f"crt6d show: {e}", file=sys.stderr)
        return 2
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(args.out), out):
        print(f"crt6d show: cannot write {args.out}", file=sys.stderr)
        return 2
    print(f"{args.out}: scene {image.scene_id} image {image.im_id}, {len(image.instances)} instances"
          f"{'' if models is None else f', models {models}'}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
