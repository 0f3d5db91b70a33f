"""What of the photo gap is the objects' own appearance? Run a checkpoint on real photos as they are and with
the annotated objects replaced by their renders at the true pose, and print how the poses change.

    python scripts/probe_appearance.py --checkpoint model/assets/default.safetensors --data ../shared/lmo \\
        --split real-dev --split real-val [--modes photo,paste,interior,outline] [--png paste.png]

Each photo's annotated objects are drawn with the project's renderer (``crt6d.model.data.render``: vertex
colours, one directional light and ambient, depth-tested against each other) at their ground-truth poses,
and the rendered pixels replace the photo's within each instance's ``bbox_visib`` (objects that are not
annotated, such as LM-O's bench vise, are not in the render, so where one of them hides an annotated object
inside its visible box the render is drawn over it). Modes:

* ``photo``: the photos as they are;
* ``paste``: every rendered pixel of the objects;
* ``interior``: only the objects' inner pixels (the rendered mask eroded by 3 px), the outline stays the photo's;
* ``outline``: only the 3 px band along the outline, the interior stays the photo's;
* ``paste-blur``: ``paste`` with the render blurred (Gaussian, sigma 1.2 px);
* ``paste-flat``: ``paste`` lit by ambient light only (the vertex colours as they are);
* ``paste-mean``: ``paste`` with each object's render shifted to the photo's mean colour under its mask.

Every valid target is cropped from its ground-truth box (``crt6d eval --boxes gt``) and run through the
inference core (the code ``crt6d serve`` runs) from the coarse pose, or with ``--start truth`` from the exact
true pose (``crt6d eval``'s hold figure: how many stay within 0.1 d). Printed per split and mode, at the last
iteration unless stated: ADD(-S)@0.1d at every iteration, the median rotation error (objects without
symmetries), the share within 30 degrees, the median |depth error| and the signed median depth error per
object (``t_z / t_z,gt - 1``). The photos are only read, never learned from.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

MODES = ("photo", "paste", "interior", "outline", "paste-blur", "paste-flat", "paste-mean")


class PastedImage:
    """A BopImage stand-in whose ``load_rgb`` returns the photo with its annotated objects re-drawn (``mode``)."""

    def __init__(self, image, mode: str, renderer, known: set[int]) -> None:
        self.image, self.mode, self.renderer, self.known = image, mode, renderer, known
        self.K = image.K

    def load_rgb(self) -> np.ndarray:
        import cv2

        from crt6d.model.data.render import DrawItem, Lighting

        rgb = self.image.load_rgb()
        if self.mode == "photo":
            return rgb
        items = []
        for inst in self.image.instances:
            if inst.obj_id in self.known:
                pose = np.eye(4)
                pose[:3, :3], pose[:3, 3] = inst.R, inst.t
                items.append(DrawItem(f"obj/{inst.obj_id}", pose, inst_id=inst.gt_id + 1))
        light = (Lighting(ambient=(0.9, 0.9, 0.9), directions=(), colors=()) if self.mode == "paste-flat" else
                 Lighting(ambient=(0.35, 0.35, 0.35), directions=((0.0, -0.4, -1.0),), colors=((0.75, 0.75, 0.75),)))
        out = self.renderer.render(items, self.K, light)
        drawn = np.clip(out.rgb, 0.0, 1.0) ** (1 / 2.2) * 255.0  # linear light -> display encoding
        if self.mode == "paste-blur":
            drawn = cv2.GaussianBlur(drawn, (0, 0), 1.2)
        mask = np.zeros(out.inst.shape, bool)
        for inst in self.image.instances:
            if inst.obj_id not in self.known or inst.bbox_visib is None:
                continue
            x, y, w, h = inst.bbox_visib
            box = np.zeros_like(mask)
            box[max(y, 0):y + h + 1, max(x, 0):x + w + 1] = True
            own = (out.inst == inst.gt_id + 1) & box
            if self.mode == "paste-mean" and own.sum() > 20:
                drawn[own] += rgb[own].astype(np.float32).mean(0) - drawn[own].mean(0)
            mask |= own
        if self.mode in ("interior", "outline"):
            inner = cv2.erode(mask.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
            mask = inner if self.mode == "interior" else mask & ~inner
        res = rgb.astype(np.float32)
        res[mask] = drawn[mask]
        return np.clip(res + 0.5, 0, 255).astype(np.uint8)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", default="model/assets/default.safetensors")
    p.add_argument("--data", type=Path, default=Path("../shared/lmo"))
    p.add_argument("--split", action="append", help="split under --data (repeatable; default real-dev)")
    p.add_argument("--modes", default="photo,paste,interior,outline", help=f"comma-separated, of {', '.join(MODES)}")
    p.add_argument("--png", type=Path, help="write the first image of the first split in every mode, side by side")
    p.add_argument("--start", choices=("coarse", "truth"), default="coarse",
                   help="refine from the coarse pose (default) or from the exact true pose (the hold figure)")
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    bad = [m for m in modes if m not in MODES]
    if bad:
        p.error(f"--modes: unknown {bad}; known: {', '.join(MODES)}")

    import cv2
    import torch

    from crt6d.model.data.bop import BopDataset
    from crt6d.model.data.mesh import read_ply
    from crt6d.model.data.render import Renderer
    from crt6d.model.eval import metrics as M
    from crt6d.model.eval import run as E
    from crt6d.model.eval.scoring import pair_requests
    from crt6d.model.inference import InferenceCore

    torch.set_num_threads(args.threads)
    core, loaded = InferenceCore.from_checkpoint(args.checkpoint, device="cpu", precision="fp32")
    known = set(int(o) for o in loaded.objects.obj_ids)
    renderer = None
    panels = []
    splits = args.split or ["real-dev"]
    for split in splits:
        ds = BopDataset(args.data, split)
        st = E.split_targets(ds, known, None, None)
        objs, _ = E.scoring_objects(ds, sorted(known), None, E.objects_from_checkpoint(loaded.objects))
        if renderer is None and any(m != "photo" for m in modes):
            first = next(iter(st.images.values()))
            h, w = first.load_rgb().shape[:2]
            renderer = Renderer(w, h, ssaa=3)
            models = args.data / "models"  # the meshes with vertex colours (BOP: models/, beside the splits)
            for o in sorted(known):
                renderer.add_mesh(f"obj/{o}", read_ply(models / f"obj_{o:06d}.ply"))
        boxes = {(im.scene_id, im.im_id, inst.gt_id): inst.bbox_visib for im in st.images.values() for inst in im.instances}
        reqs = E.gt_requests(st.gts, st.valid, boxes, 0.0, 0)
        if args.start == "truth":
            reqs = E.init_from_noisy_gt(reqs, st.groups_gt, st.images, core.input_size, (0.0, 0.0, 0.0), 0)
        gt = {(g.scene_id, g.im_id, g.gt_id): g for gl in st.groups_gt.values() for g in gl}
        print(f"## {split}: {len(st.images)} photos, {len(reqs)} targets, from the {args.start} pose", flush=True)
        print("| mode | ADD(-S)@0.1d per iteration | rotation error, median | within 30° | depth error, median | signed depth error per object |")
        print("|---|---|---|---|---|---|")
        for mode in modes:
            images = {k: PastedImage(v, mode, renderer, known) for k, v in st.images.items()}
            if args.png is not None and split == splits[0]:
                panels.append(images[sorted(images)[0]].load_rgb())
            pred = E.run_model(core, images, reqs, None, 16, False)
            T = pred.R.shape[1]
            hits = np.zeros((len(reqs), T))
            for it in range(T):
                for g, e, err in pair_requests(reqs, pred.R[:, it], pred.t[:, it], st.groups_gt, objs):
                    if e is not None:
                        hits[e.req, it] = float(err < 0.1 * objs[g.obj_id].diameter)
            g_of = [gt[(r.scene_id, r.im_id, r.gt_id)] for r in reqs]
            dz = np.array([pred.t[i, -1, 2] / g.t[2] - 1.0 for i, g in enumerate(g_of)]) * 100.0
            rot = np.array([M.re(pred.R[i, -1], g.R) for i, g in enumerate(g_of) if not objs[g.obj_id].symmetric])
            ob = np.array([r.obj_id for r in reqs])
            bias = " ".join(f"{o}: {np.median(dz[ob == o]):+.1f}" for o in sorted(set(ob.tolist())))
            per_it = " / ".join(f"{100 * h:.1f}" for h in hits.mean(0))
            print(f"| {mode} | {per_it} | {np.median(rot):.0f}° | {100 * np.mean(rot < 30):.0f} % | "
                  f"{np.median(np.abs(dz)):.1f} % | {bias} |", flush=True)
    if args.png is not None and panels:
        cv2.imwrite(str(args.png), np.concatenate(panels, 1)[:, :, ::-1])
        print(f"wrote {args.png}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
