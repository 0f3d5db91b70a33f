"""``crt6d train-verifier``: fit and calibrate the verification head of a checkpoint on renders.

    crt6d train-verifier --checkpoint model.safetensors --data data/train_h1 data/ver_a \\
        --calib-data data/hold50 data/ver_b --out model_with_head.safetensors [--cache DIR] [--report FILE]

The pose network is frozen: every crop of every valid target of the ``--data`` and ``--calib-data`` BOP
folders (GT ``bbox_visib`` boxes, crops as served) runs through the checkpoint once, and each pose of
its trajectory (iteration 0..N) is labelled *right* when its ADD(-S) to the ground truth is under 0.1 x
the object's diameter. The head (:mod:`crt6d.model.verifier`) is fitted on ``--data`` (binary
cross-entropy, Adam, full batch), then calibrated per iteration with Platt scaling on ``--calib-data``,
which must be other images. The output is ``--checkpoint`` with the head added and nothing else changed
(:func:`crt6d.model.checkpoint.with_verifier`: same pose tensors, same poses). Real photos never enter
here: measure the result with ``crt6d eval`` on them.

``--cache DIR`` keeps each folder's network outputs (keyed by checkpoint, folder and box options), so
trying other feature groups or head sizes does not run the network again. ``--report FILE`` writes the
fit and calibration sets' AUROC / ECE / top-quarter hit rate per iteration (:mod:`crt6d.model.eval.confidence`).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np

from crt6d.model.checkpoint import file_sha256
from crt6d.model.verifier import DEFAULT_GROUPS, FEATURE_GROUPS, HIT_FACTOR, VerifierConfig, VerifierHead, features


# --------------------------------------------------------------------------------------------- data
def extract(core, data: Path, models: Path | None = None, batch: int = 32, jitter: float = 0.0, seed: int = 0,
            max_images: int | None = None, progress: bool = False) -> dict[str, np.ndarray]:
    """Run every valid target crop of the BOP folder ``data`` through ``core`` (an InferenceCore) and return
    its trajectory and labels: ``R`` [N,T,3,3], ``t`` [N,T,3], ``kp2d`` [N,T,K,2], ``pooled`` [N,T,d],
    ``obj_idx`` [N], ``det`` [N,4] (the box, x y w h), ``err`` [N,T] ADD(-S) mm, ``diam`` [N] mm, ``image``
    [N,2] (scene, im), and the crops themselves: ``crop`` [N,s,s,3] uint8, ``box`` [N,3], ``K`` [N,3,3]."""
    from crt6d.model.data.bop import BopDataset
    from crt6d.model.eval import metrics
    from crt6d.model.eval.run import gt_requests, objects_from_checkpoint, scoring_objects, split_targets
    from crt6d.model.inference import CropInput

    ds = BopDataset(data, None)
    known = set(int(o) for o in core.objects.obj_ids)
    st = split_targets(ds, known, None, max_images)
    bboxes = {(im.scene_id, im.im_id, inst.gt_id): inst.bbox_visib for im in st.images.values() for inst in im.instances}
    requests = gt_requests(st.gts, st.valid, bboxes, jitter, seed)
    objs, _ = scoring_objects(ds, sorted(known), models, objects_from_checkpoint(core.objects))
    gt = {(g.scene_id, g.im_id, g.gt_id): g for gl in st.groups_gt.values() for g in gl}
    order = sorted(range(len(requests)), key=lambda i: (requests[i].scene_id, requests[i].im_id))
    out: dict[str, list] = {k: [None] * len(requests) for k in ("R", "t", "kp2d", "pooled", "crop", "box", "K")}
    cache_key, cache_img = None, None
    n = core.n_refiners
    t0 = time.monotonic()
    for b0 in range(0, len(order), batch):
        idx = order[b0:b0 + batch]
        crops = []
        for i in idx:
            r = requests[i]
            key = (r.scene_id, r.im_id)
            if key != cache_key:
                cache_key, cache_img = key, st.images[key].load_rgb()
            (crop,), (box,) = core.crop(cache_img, [r.bbox])
            crops.append(CropInput(crop, core.objects.index_of(r.obj_id), box, np.asarray(st.images[key].K, np.float64),
                                   n, keypoints=True, features=True, bbox=np.asarray(r.bbox, np.float64)))
        outs, _ = core.run(crops)
        for o, c, i in zip(outs, crops, idx):
            out["R"][i], out["t"][i], out["kp2d"][i], out["pooled"][i] = o.R, o.t, o.kp2d, o.pooled
            out["crop"][i], out["box"][i], out["K"][i] = c.crop, c.box, c.K
        if progress:
            print(f"\r{data}: {min(b0 + batch, len(order))}/{len(order)} crops, {time.monotonic() - t0:.0f} s",
                  end="", file=sys.stderr, flush=True)
    if progress:
        print(file=sys.stderr)
    err = np.zeros((len(requests), n + 1))
    for i, r in enumerate(requests):
        g, ob = gt[(r.scene_id, r.im_id, r.gt_id)], objs[r.obj_id]
        for k in range(n + 1):
            err[i, k] = metrics.add_s_auto(out["R"][i][k], out["t"][i][k], g.R, g.t, ob.points, ob.symmetric)
    res = {k: np.stack(v).astype(np.uint8 if k == "crop" else np.float32) if v else np.zeros((0,))
           for k, v in out.items()}
    res.update(obj_idx=np.array([core.objects.index_of(r.obj_id) for r in requests], np.int64),
               det=np.array([r.bbox for r in requests], np.float32).reshape(-1, 4), err=err,
               diam=np.array([objs[r.obj_id].diameter for r in requests], np.float64),
               image=np.array([(r.scene_id, r.im_id) for r in requests], np.int64).reshape(-1, 2))
    return res


def cached_extract(core, checkpoint_sha: str, data: Path, cache: Path | None, **kw) -> dict[str, np.ndarray]:
    """:func:`extract`, kept as an npz under ``cache`` (None: not kept)."""
    if cache is None:
        return extract(core, data, **kw)
    models = kw.get("models")
    tag = json.dumps({"ckpt": checkpoint_sha, "data": str(Path(data).resolve()), "precision": core.precision,
                      "models": None if models is None else str(Path(models).resolve()),
                      **{k: kw.get(k) for k in ("jitter", "seed", "max_images")}}, sort_keys=True)
    path = Path(cache) / f"verifier_{hashlib.sha256(tag.encode()).hexdigest()[:16]}.npz"
    if path.exists():
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    res = extract(core, data, **kw)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **res, tag=np.array(tag))
    return {k: v for k, v in res.items()}


def merge(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    keys = [k for k in parts[0] if k != "tag"]
    out = {k: np.concatenate([p[k] for p in parts]) for k in keys}
    out["source"] = np.concatenate([np.full(len(p["obj_idx"]), i) for i, p in enumerate(parts)])
    return out


def design(config: VerifierConfig, d: dict[str, np.ndarray], points: np.ndarray | None = None, chunk: int = 512):
    """(features [N,T,F] float32 tensor, labels [N,T] float32 tensor) of an extracted set; ``points``
    [n_objects,M,3] the checkpoint's model points (for the ``edges`` group)."""
    import torch

    parts = []
    for a in range(0, len(d["obj_idx"]), chunk):
        sl = slice(a, a + chunk)
        obj = torch.from_numpy(d["obj_idx"][sl])
        edges = "edges" in config.groups
        parts.append(features(
            config, torch.from_numpy(d["R"][sl]), torch.from_numpy(d["t"][sl]), torch.from_numpy(d["kp2d"][sl]),
            obj, torch.from_numpy(d["det"][sl]), torch.from_numpy(d["diam"][sl]).float(),
            torch.from_numpy(d["pooled"][sl]),
            images=torch.from_numpy(d["crop"][sl]).permute(0, 3, 1, 2).float() / 255.0 if edges else None,
            box=torch.from_numpy(d["box"][sl]) if edges else None, K=torch.from_numpy(d["K"][sl]) if edges else None,
            points=torch.from_numpy(np.asarray(points, np.float32))[obj] if edges else None))
    x = torch.cat(parts) if parts else torch.zeros(0)
    y = torch.from_numpy((d["err"] < config.hit_factor * d["diam"][:, None]).astype(np.float32))
    return x, y


# ---------------------------------------------------------------------------------------------- fit
def fit(config: VerifierConfig, x, y, epochs: int = 400, lr: float = 3e-3, weight_decay: float = 1e-3,
        seed: int = 0) -> VerifierHead:
    """Fit the head's standardisation and MLP on (x [N,T,F], y [N,T]): full-batch Adam on the binary
    cross-entropy of every pose; the calibration is left at identity."""
    import torch

    torch.manual_seed(seed)
    head = VerifierHead(config)
    flat = x.reshape(-1, x.shape[-1])
    with torch.no_grad():
        head.mean.copy_(flat.mean(0))
        head.std.copy_(flat.std(0).clamp_min(1e-3))
    opt = torch.optim.AdamW(head.mlp.parameters(), lr=lr, weight_decay=weight_decay)
    loss_fn = torch.nn.BCEWithLogitsLoss()
    head.train()
    for _ in range(epochs):
        opt.zero_grad()
        loss = loss_fn(head.logits(x), y)
        loss.backward()
        opt.step()
    return head.eval()


def calibrate(head: VerifierHead, x, y) -> list[dict]:
    """Fit Platt scaling per iteration on (x, y) (binary cross-entropy, L-BFGS, a = exp(log a) > 0 so the
    calibration never reverses the head's ranking); returns (a, b) per iteration. An iteration whose
    calibration set is all right or all wrong keeps a = 1 and gets b from the smoothed base rate."""
    import torch

    with torch.no_grad():
        z = head.logits(x)
    out = []
    for it in range(z.shape[1]):
        zi, yi = z[:, it], y[:, it]
        log_a = torch.zeros((), requires_grad=True)
        b = torch.zeros((), requires_grad=True)
        if 0 < float(yi.sum()) < len(yi):
            opt = torch.optim.LBFGS([log_a, b], lr=0.5, max_iter=200, line_search_fn="strong_wolfe")

            def closure():
                opt.zero_grad()
                loss = torch.nn.functional.binary_cross_entropy_with_logits(log_a.exp() * zi + b, yi)
                loss.backward()
                return loss

            opt.step(closure)
            av, bv = float(log_a.detach().exp()), float(b.detach())
        else:
            p = (float(yi.sum()) + 0.5) / (len(yi) + 1.0)
            av, bv = 1.0, float(np.log(p / (1 - p))) - float(zi.mean())
        with torch.no_grad():
            head.calib_a[it] = av
            head.calib_b[it] = bv
        out.append({"iteration": it, "a": av, "b": bv})
    return out


def evaluate_head(head: VerifierHead, x, y) -> dict:
    import torch

    from crt6d.model.eval.confidence import report

    with torch.no_grad():
        c = head(x).numpy()
    rep = report(c, y.numpy())
    return {it: {k: v for k, v in d.items() if k != "bins"} for it, d in rep.items()}


# ---------------------------------------------------------------------------------------------- main
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="crt6d train-verifier", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, type=Path, help="the checkpoint whose poses the head verifies")
    p.add_argument("--data", required=True, type=Path, nargs="+", help="BOP folders (renders) to fit the head on")
    p.add_argument("--calib-data", required=True, type=Path, nargs="+",
                   help="BOP folders (other renders) to calibrate it on")
    p.add_argument("--out", required=True, type=Path, help="the checkpoint with the head")
    p.add_argument("--models", type=Path, default=None, help="BOP models folder for the labels' ADD(-S) "
                   "(default: each folder's models_eval / models, else the checkpoint's points)")
    p.add_argument("--groups", nargs="+", default=list(DEFAULT_GROUPS), choices=FEATURE_GROUPS,
                   help=f"feature groups the head reads (default: {' '.join(DEFAULT_GROUPS)})")
    p.add_argument("--hidden", type=int, default=64, help="MLP hidden width (0: logistic regression)")
    p.add_argument("--epochs", type=int, default=400)
    p.add_argument("--lr", type=float, default=3e-3)
    p.add_argument("--weight-decay", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--box-jitter", type=float, default=0.0, help="jitter the GT boxes as crt6d eval --box-jitter")
    p.add_argument("--max-images", type=int, default=None, help="only the first N images of each folder")
    p.add_argument("--batch", type=int, default=32, help="crops per forward pass")
    p.add_argument("--device", default="cpu")
    p.add_argument("--precision", default="auto", choices=("auto", "fp32", "bf16", "fp16"))
    p.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    p.add_argument("--cache", type=Path, default=None, help="keep the network outputs of each folder here")
    p.add_argument("--report", type=Path, default=None, help="write the fit / calibration report (JSON) here")
    p.add_argument("--no-progress", action="store_true")
    return p


def train(args) -> dict:
    import torch

    from crt6d.model.checkpoint import with_verifier
    from crt6d.model.inference import InferenceCore

    if args.threads:
        torch.set_num_threads(args.threads)
    overlap = {p.resolve() for p in args.data} & {p.resolve() for p in args.calib_data}
    if overlap:
        raise ValueError(f"--data and --calib-data share {sorted(map(str, overlap))}: calibrate on other renders")
    core, loaded = InferenceCore.from_checkpoint(args.checkpoint, device=args.device, precision=args.precision)
    sha = file_sha256(args.checkpoint)
    kw = dict(models=args.models, batch=args.batch, jitter=args.box_jitter, seed=args.seed,
              max_images=args.max_images, progress=not args.no_progress)
    fit_set = merge([cached_extract(core, sha, d, args.cache, **kw) for d in args.data])
    cal_set = merge([cached_extract(core, sha, d, args.cache, **kw) for d in args.calib_data])
    cfg = loaded.config
    config = VerifierConfig(n_iterations=cfg.n_refiners, n_objects=len(loaded.objects), d_model=cfg.d_model,
                            groups=list(args.groups), hidden=args.hidden, hit_factor=HIT_FACTOR)
    points = np.asarray(loaded.objects.model_points, np.float32)
    x_fit, y_fit = design(config, fit_set, points)
    x_cal, y_cal = design(config, cal_set, points)
    torch.manual_seed(args.seed)
    head = fit(config, x_fit, y_fit, args.epochs, args.lr, args.weight_decay, args.seed)
    calibration = calibrate(head, x_cal, y_cal)
    report = {
        "checkpoint": str(args.checkpoint), "checkpoint_sha256": sha, "out": str(args.out),
        "config": config.model_dump(),
        "fit": {"data": [str(d) for d in args.data], "crops": int(len(y_fit)),
                "hit_rate_per_iteration": [round(float(v), 4) for v in y_fit.mean(0)],
                "epochs": args.epochs, "lr": args.lr, "weight_decay": args.weight_decay, "seed": args.seed,
                "metrics": evaluate_head(head, x_fit, y_fit)},
        "calibration": {"data": [str(d) for d in args.calib_data], "crops": int(len(y_cal)),
                        "hit_rate_per_iteration": [round(float(v), 4) for v in y_cal.mean(0)],
                        "platt": calibration, "metrics": evaluate_head(head, x_cal, y_cal)},
        "box_jitter": args.box_jitter,
    }
    extra = {"verifier": {"fit_data": report["fit"]["data"], "calib_data": report["calibration"]["data"],
                          "groups": config.groups, "hidden": config.hidden, "epochs": args.epochs,
                          "seed": args.seed, "box_jitter": args.box_jitter,
                          "calib_auroc_last": report["calibration"]["metrics"][str(cfg.n_refiners)]["auroc"]}}
    with_verifier(args.checkpoint, args.out, head, extra)
    return report


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        report = train(args)
    except (FileNotFoundError, ValueError, KeyError) as e:
        print(f"crt6d train-verifier: error: {e}", file=sys.stderr)
        return 1
    text = json.dumps(report, indent=1)
    if args.report is not None:
        args.report.parent.mkdir(parents=True, exist_ok=True)
        args.report.write_text(text + "\n")
    from crt6d.model.eval.confidence import format_report

    for part in ("fit", "calibration"):
        print(f"{part} ({report[part]['crops']} crops):")
        print(format_report({it: {**d} for it, d in report[part]["metrics"].items()}))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
