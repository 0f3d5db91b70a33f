"""``crt6d train``: train CRT-6D on BOP-format datasets.

The paper's recipe: the CRT-6D objective (:mod:`.loss`), Ranger (RAdam + Lookahead), lr 1e-4 constant
then cosine annealing from 85% of training, batch 32 by default, no lower backbone LR; bf16 autocast
where the hardware supports it (the one rule of :func:`crt6d.model.inference.resolve_precision`: CPUs
with AMX, CUDA GPUs with bf16), channels_last.

Four options leave the paper's recipe, for from-scratch training on a small budget (README):
``--optim adamw`` (AdamW without weight decay instead of Ranger), ``--aux W`` (a training-only dense
auxiliary loss on the backbone, :mod:`.aux`; uses depth and visible masks where the data has them) and
``--refine-from-gt P`` (part of the refiner cascades start from perturbed ground truth,
:mod:`.perturb`); ``--cascade-trust TAU`` trains the later refiners only on crops one local
correction can still save (:mod:`.loss`). All are off by default.

Run folder ``--out RUN``: ``state.pt`` (weights, optimiser incl. Lookahead slow weights, scheduler,
step, RNG, config, object set; read back with ``weights_only=True``), ``model.safetensors`` (the
servable checkpoint, refreshed at every checkpoint), ``log.csv`` (one row per logged step) and
``config.json``. ``--resume`` continues exactly: the sample stream is a pure function of (seed,
position) and the position is saved, so an interrupted run and an uninterrupted one see the same
batches and reach the same weights. A resume keeps the run's ``--iters`` unless given a new total,
which stretches the lr schedule.

Multi-GPU / multi-node: launch the same command with ``torchrun --nproc-per-node G [--nnodes ...]``;
each rank takes every WORLD_SIZE-th sample of the one global stream (batch is per rank) and gradients
are averaged by DistributedDataParallel. Nothing else changes.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import os
import sys
import time
from pathlib import Path

DEFAULT_ITERS = 20000  # --iters of a new run


def _amp_dtype(choice: str, device):
    """--amp -> autocast dtype, by the inference core's precision rule ("off" = fp32)."""
    from crt6d.model.inference import resolve_precision

    return resolve_precision("fp32" if choice == "off" else choice, device)


class StreamSampler:
    """Infinite sample stream: global position p -> EpochSampler index of epoch p // n, slot p % n.

    Rank r of W yields positions r, r + W, ... starting at ``start`` (a global position)."""

    def __init__(self, base, start: int = 0, rank: int = 0, world: int = 1) -> None:
        self.base, self.start, self.rank, self.world = base, int(start), rank, world

    def __iter__(self):
        n = self.base.n
        p = self.start
        cache_epoch, cache = -1, None
        while True:
            if p % self.world == self.rank:
                e = p // n
                if e != cache_epoch:
                    cache_epoch, cache = e, self.base.indices(e)
                yield int(cache[p % n])
            p += 1

    def __len__(self) -> int:  # pragma: no cover - infinite
        return 2 ** 62


def build_objects(models: str, n_keypoints: int):
    from crt6d.model.objects import ObjectSet, procedural_object_set

    if models == "procedural":
        return procedural_object_set(n_keypoints=n_keypoints)
    return ObjectSet.from_bop_models(models, n_keypoints=n_keypoints)


def _find_models(data_dirs: list[str]) -> str:
    for d in data_dirs:
        for cand in (Path(d) / "models", Path(d).parent / "models"):
            if (cand / "models_info.json").exists() and list(cand.glob("obj_*.ply")):
                return str(cand)
    raise SystemExit("crt6d train: no models folder with PLYs next to --data; pass --models DIR or --models procedural")


def train(args) -> dict:
    import numpy as np
    import torch
    import torch.distributed as dist
    from torch.utils.data import DataLoader

    from crt6d.model import geometry as G
    from crt6d.model.checkpoint import save_checkpoint
    from crt6d.model.config import ModelConfig, get_preset
    from crt6d.model.data.bop import BopDataset
    from crt6d.model.data.dataset import EpochSampler, SampleConfig, TrainSamples, _worker_init
    from crt6d.model.network import build_model
    from crt6d.model.backbone import backbone_stage_prefixes
    from crt6d.model.objects import ObjectSet
    from crt6d.model.train.loss import PoseLoss, lambda_at
    from crt6d.model.train.perturb import DEFAULT_NOISE, perturb_poses
    from crt6d.model.train.ranger import Ranger

    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    if args.device == "auto":
        device = torch.device(f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu")
    else:
        device = torch.device(args.device if args.device != "cuda" else f"cuda:{local_rank}")
    if world > 1:
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
        if device.type == "cuda":
            torch.cuda.set_device(device)
    if args.threads:
        torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    state_path = out / "state.pt"
    state = None
    if args.resume and state_path.exists():
        state = torch.load(state_path, map_location="cpu", weights_only=True)
    elif args.resume and rank == 0:
        print(f"crt6d train: --resume but no {state_path}; starting fresh", file=sys.stderr)

    if state is not None:
        config = ModelConfig.from_stored_json(state["config"])
        obj_meta = json.loads(state["objects_meta"])
        objects = ObjectSet.from_dict(obj_meta, {k: v.numpy() for k, v in state["objects_arrays"].items()})
        hp = json.loads(state["hparams"])
    elif args.init:
        from crt6d.model.checkpoint import load_checkpoint

        init = load_checkpoint(args.init)
        config, objects = init.config, init.objects
        if args.override:  # e.g. '{"head_activation": "layernorm_gelu"}' with --reinit for the changed parts
            config = config.with_overrides(**json.loads(args.override))
    else:
        overrides = json.loads(args.override) if args.override else {}
        config = get_preset(args.preset, **overrides)
        objects = build_objects(args.models or _find_models(args.data), config.n_keypoints)
    if state is None:
        hp = {"iters": DEFAULT_ITERS if args.iters is None else args.iters, "init": args.init, "batch": args.batch,
              "lr": args.lr, "seed": args.seed,
              "lambda_schedule": args.lambda_schedule, "alpha": args.alpha, "data": args.data,
              "data_weights": args.data_weights, "amp": args.amp, "preset": args.preset,
              "min_visib": args.min_visib, "augment": not args.no_augment, "optim": args.optim,
              "aux": args.aux, "refine_from_gt": args.refine_from_gt or 0.0, "reinit": args.reinit,
              "freeze": args.freeze, "freeze_backbone_stages": args.freeze_backbone_stages, "perturb": list(args.perturb or DEFAULT_NOISE),
              "perturb_min_scale": args.perturb_min_scale or 1.0, "cascade_trust": args.cascade_trust or 0.0}
    if state is not None:  # training-only options that may change on resume
        for key, value in (("refine_from_gt", args.refine_from_gt), ("perturb", args.perturb),
                           ("perturb_min_scale", args.perturb_min_scale), ("cascade_trust", args.cascade_trust)):
            if value is not None:
                hp[key] = list(value) if isinstance(value, (list, tuple)) else value
    iters, batch, seed = hp["iters"], hp["batch"], hp["seed"]
    if args.iters is not None and state is not None and args.iters != iters:
        hp["iters"] = iters = args.iters  # allow extending a run (the schedule stretches)

    torch.manual_seed(seed)
    model = build_model(config, objects)
    if state is None and args.init:  # fine-tune: weights only, fresh optimiser
        fresh = tuple(args.reinit or ())
        keep = {k: v for k, v in init.model.state_dict().items() if not k.startswith(fresh)}
        missing, unexpected = model.load_state_dict(keep, strict=False)
        wanted = [k for k in model.state_dict() if k.startswith(fresh)]
        if unexpected or sorted(missing) != sorted(wanted):
            raise SystemExit(f"crt6d train: --init {args.init} does not fit the model: missing "
                             f"{sorted(set(missing) - set(wanted))[:5]}, unexpected {unexpected[:5]}")
    frozen = tuple(hp.get("freeze") or ()) + backbone_stage_prefixes(config.backbone, int(hp.get("freeze_backbone_stages") or 0))
    for name, p in model.named_parameters():
        if name.startswith(frozen):
            p.requires_grad_(False)
    if frozen and not any(p.requires_grad for p in model.parameters()):
        raise SystemExit(f"crt6d train: --freeze {' '.join(frozen)} leaves nothing to train")
    model = model.to(device).to(memory_format=torch.channels_last)
    trust = float(hp.get("cascade_trust", 0.0))
    loss_fn = PoseLoss(objects, alpha=hp["alpha"], trust=trust).to(device)
    aux_w = float(hp.get("aux", 0.0))
    aux_head = aux_loss = None
    aux_stride = 0
    train_net = model
    if aux_w > 0:
        from crt6d.model.train.aux import STRIDE as aux_stride
        from crt6d.model.train.aux import AuxHead, AuxLoss, TrainNet

        if config.n_levels < 3:
            raise SystemExit("crt6d train: --aux needs n_levels >= 3 (it reads the s/8 and s/16 maps)")
        aux_head = AuxHead(config.d_model).to(device).to(memory_format=torch.channels_last)
        aux_loss = AuxLoss([len(sy) > 1 for sy in objects.symmetries]).to(device)
        train_net = TrainNet(model, aux_head)
    if hp.get("optim", "ranger") == "adamw":
        opt = torch.optim.AdamW([p for p in train_net.parameters() if p.requires_grad], lr=hp["lr"], weight_decay=0.0)
    else:
        opt = Ranger([p for p in train_net.parameters() if p.requires_grad], lr=hp["lr"])
    anneal_from = int(0.85 * iters)

    def lr_factor(step: int) -> float:
        if step < anneal_from:
            return 1.0
        return 0.5 * (1 + math.cos(math.pi * min(1.0, (step - anneal_from) / max(1, iters - anneal_from))))

    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_factor)
    step = 0
    if state is not None:
        model.load_state_dict(state["model"])
        if aux_head is not None:
            aux_head.load_state_dict(state["aux"])
        opt.load_state_dict(state["optim"])
        sched.load_state_dict(state["sched"])
        step = int(state["step"])
        torch.set_rng_state(state["rng"])
    net = train_net
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(train_net, device_ids=[device.index] if device.type == "cuda" else None,
                                                        find_unused_parameters=True)

    datasets = [BopDataset(d) for d in hp["data"]]
    sample_cfg = SampleConfig(input_size=config.input_size, min_visib_fract=hp["min_visib"],
                              aux_stride=aux_stride)
    sample_cfg = dataclasses.replace(sample_cfg, augment=dataclasses.replace(sample_cfg.augment, background_dir=getattr(args, "backgrounds", None)))
    if not hp.get("augment", True):
        sample_cfg = dataclasses.replace(sample_cfg, augment=None, zoom=None)
    samples = TrainSamples(datasets, objects, sample_cfg, seed=seed, cache_mb=args.cache_mb)
    weights = None
    if hp.get("data_weights"):
        d = samples.dataset_index()
        counts = np.bincount(d, minlength=len(datasets)).astype(np.float64)
        w = np.asarray(hp["data_weights"], np.float64)
        weights = w[d] / np.maximum(counts[d], 1.0)
    base = EpochSampler(len(samples), seed=seed, weights=weights)
    sampler = StreamSampler(base, start=step * batch * world, rank=rank, world=world)
    loader = DataLoader(samples, batch_size=batch, sampler=sampler, num_workers=args.workers,
                        persistent_workers=args.workers > 0, worker_init_fn=_worker_init if args.workers > 0 else None,
                        prefetch_factor=4 if args.workers > 0 else None, drop_last=True)
    amp = _amp_dtype(hp["amp"], device)
    scaler = torch.amp.GradScaler(device.type, enabled=amp is torch.float16)

    if rank == 0:
        (out / "config.json").write_text(json.dumps({"model": config.model_dump(), "train": hp,
                                                      "objects": objects.obj_ids}, indent=2))
    log_path = out / "log.csv"
    n_t = config.n_refiners + 1
    fields = (["step", "lr", "lambda", "loss", "crops_per_s"] + [f"L{i}" for i in range(n_t)]
              + [f"re{i}_deg" for i in range(n_t)] + [f"te{i}_mm" for i in range(n_t)]
              + (["aux_mask", "aux_xyz"] if aux_w > 0 else [])
              + ([f"trusted{i}" for i in range(2, n_t)] if trust > 0 else []))
    if rank == 0 and (state is None or not log_path.exists()):
        with open(log_path, "w", newline="") as f:
            csv.writer(f).writerow(fields)
    elif rank == 0:  # resumed with other logged columns (e.g. --cascade-trust turned on): re-head the log
        with open(log_path, newline="") as f:
            header = next(csv.reader(f), [])
        if header != fields:
            with open(log_path, newline="") as f:
                old_rows = list(csv.DictReader(f))
            with open(log_path, "w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore", restval="")
                w.writeheader()
                w.writerows(old_rows)

    def save(final: bool = False) -> None:
        if rank != 0:
            return
        obj_meta, arrays = objects.to_dict()
        st = {"model": model.state_dict(), "optim": opt.state_dict(), "sched": sched.state_dict(), "step": step,
              "rng": torch.get_rng_state(), "config": config.model_dump_json(), "objects_meta": json.dumps(obj_meta),
              "objects_arrays": {k: torch.from_numpy(v) for k, v in arrays.items()}, "hparams": json.dumps(hp)}
        if aux_head is not None:
            st["aux"] = aux_head.state_dict()
        tmp = state_path.with_suffix(".tmp")
        torch.save(st, tmp)
        os.replace(tmp, state_path)
        save_checkpoint(out / "model.safetensors", model, config, objects,
                        extra={"step": step, "iters": iters, "data": hp["data"], "preset": hp["preset"]})

    try:
        from tqdm import tqdm
        bar = tqdm(total=iters, initial=step, disable=rank != 0 or args.quiet, dynamic_ncols=True, desc="train")
    except ImportError:  # pragma: no cover
        bar = None
    train_net.train()
    for name, module in model.named_modules():  # frozen parts keep their BatchNorm statistics
        if (name + ".").startswith(frozen):
            module.eval()
    p_gt = float(hp.get("refine_from_gt", 0.0))
    noise = tuple(hp.get("perturb") or DEFAULT_NOISE)  # runs older than --perturb used the defaults
    min_scale = float(hp.get("perturb_min_scale", 1.0))
    it = iter(loader)
    t_log, n_log = time.perf_counter(), 0
    last = {}
    t_start = time.monotonic()
    stop_at = min(iters, args.stop_after) if args.stop_after else iters
    while step < stop_at:
        b = next(it)
        imgs = b["image"].to(device, non_blocking=True).contiguous(memory_format=torch.channels_last)
        idx, box, K = b["obj_idx"].to(device), b["box"].to(device), b["K"].to(device)
        R_gt, t_gt, g_gt = b["R"].to(device), b["t"].to(device), b["gamma"].to(device)
        lam = lambda_at(step, iters, config.n_refiners, hp["lambda_schedule"])
        restart = None
        if p_gt > 0 and config.n_refiners > 0:
            gen = torch.Generator().manual_seed(seed * 1_000_003 + step * world + rank)
            mask = torch.rand(imgs.shape[0], generator=gen) < p_gt
            Rp, tp = perturb_poses(R_gt.float(), t_gt.float(), box.float(), K.float(), config.input_size, gen,
                                   *noise, min_scale=min_scale)
            restart = (Rp, tp, mask.to(device))
        with torch.autocast(device.type, dtype=amp or torch.float32, enabled=amp is not None):
            outp = net(imgs, idx, box, K, restart=restart) if restart is not None else net(imgs, idx, box, K)
        if aux_head is not None:
            outp, aux_pred = outp
        loss, parts = loss_fn(outp, R_gt, g_gt, idx, lam)
        if aux_head is not None:
            la, aux_parts = aux_loss(aux_pred, b["aux_mask"].to(device), b["xyz"].to(device),
                                     b["xyz_weight"].to(device), idx, b["aux_mask_weight"].to(device))
            loss = loss + aux_w * la
            parts.update(aux_parts)
        opt.zero_grad(set_to_none=True)
        scaler.scale(loss).backward()
        if args.clip > 0:
            scaler.unscale_(opt)
            torch.nn.utils.clip_grad_norm_(train_net.parameters(), args.clip)
        scaler.step(opt)
        scaler.update()
        sched.step()
        step += 1
        n_log += imgs.shape[0]
        loss_value = loss.item()
        if not math.isfinite(loss_value):
            raise FloatingPointError(f"loss became {loss_value} at step {step}")
        if step % args.log_every == 0 or step == iters:
            with torch.no_grad():
                re = G.rotation_angle_deg(outp.R.detach().float(), R_gt[:, None].float()).mean(0)
                te = (outp.t.detach().float() - t_gt[:, None].float()).norm(dim=-1).mean(0)
            dt = time.perf_counter() - t_log
            row = {"step": step, "lr": sched.get_last_lr()[0], "lambda": lam, "loss": loss_value,
                   "crops_per_s": n_log * world / max(dt, 1e-9)}
            row.update({f"L{i}": float(parts["L"][i]) for i in range(n_t)})
            row.update({f"re{i}_deg": float(re[i]) for i in range(n_t)})
            row.update({f"te{i}_mm": float(te[i]) for i in range(n_t)})
            if aux_head is not None:
                row.update({k: float(parts[k]) for k in ("aux_mask", "aux_xyz")})
            if trust > 0:
                row.update({f"trusted{i}": float(parts["trusted"][i]) for i in range(2, n_t)})
            last = row
            t_log, n_log = time.perf_counter(), 0
            if rank == 0:
                with open(log_path, "a", newline="") as f:
                    csv.writer(f).writerow([row[k] for k in fields])
                if bar is not None:
                    bar.set_postfix_str(f"loss {row['loss']:.3f} | re " + "/".join(f"{float(x):.0f}" for x in re)
                                        + "° | te " + "/".join(f"{float(x):.0f}" for x in te) + f" mm | {row['crops_per_s']:.0f} crops/s")
        if bar is not None:
            bar.update(1)
        out_of_time = args.time_limit and (time.monotonic() - t_start) > 60 * args.time_limit
        if step % args.ckpt_every == 0 or step == stop_at or out_of_time:
            save()
        if out_of_time:
            if rank == 0:
                print(f"crt6d train: time limit reached at step {step}; continue with --resume", file=sys.stderr)
            break
    if bar is not None:
        bar.close()
    if world > 1:
        dist.destroy_process_group()
    return last


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="crt6d train", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", action="append", required=True, help="BOP dataset folder (repeatable)")
    ap.add_argument("--data-weights", type=float, nargs="+", default=None, help="share of each --data in the batches")
    ap.add_argument("--models", default=None, help="BOP models folder or 'procedural' (default: next to --data)")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--init", default=None, help="start from this checkpoint's weights, config and objects "
                                                 "(e.g. the bundled model); fresh optimiser and schedule")
    ap.add_argument("--reinit", nargs="+", default=None, metavar="PREFIX",
                    help="with --init: leave the parameters whose names start with these prefixes freshly "
                         "initialised (e.g. refiners query_ to retrain the cascade on the init's backbone)")
    ap.add_argument("--freeze", nargs="+", default=None, metavar="PREFIX",
                    help="do not train the parameters whose names start with these prefixes (e.g. backbone "
                         "coarse: train only the refiner cascade on an existing model; frozen modules also keep "
                         "their BatchNorm statistics)")
    ap.add_argument("--freeze-backbone-stages", type=int, default=0, metavar="N",
                    help="do not train the backbone's stem and its first N stages (ResNet: of 4 layers, "
                         "efficientnet_lite0: of 7 blocks); their BatchNorm statistics stay as loaded")
    ap.add_argument("--override", default=None, help="JSON of ModelConfig field overrides (also applies on top of --init's config)")
    ap.add_argument("--out", required=True, help="run folder")
    ap.add_argument("--iters", type=int, default=None,
                    help="total training steps (default 20000); on --resume, a new total stretches the schedule, "
                         "and leaving it out keeps the run's own")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--optim", default="ranger", choices=["ranger", "adamw"],
                    help="ranger (the paper's RAdam + Lookahead) or adamw (no weight decay; learns much faster "
                         "from scratch on a CPU budget, see README)")
    ap.add_argument("--alpha", type=float, default=3.0)
    ap.add_argument("--refine-from-gt", type=float, default=None, metavar="P",
                    help="training only: with probability P per crop the refiner cascade starts from the ground "
                         "truth perturbed by --perturb (model/train/perturb.py) "
                         "instead of the coarse pose, so the refiners learn local corrections (default 0; "
                         "can be changed on --resume)")
    ap.add_argument("--perturb", type=float, nargs=3, default=None, metavar=("ROT_DEG", "XY", "Z"),
                    help="the --refine-from-gt noise: rotation sigma per axis (deg), crop-centre shift sigma "
                         "(crop sides), log-depth sigma (default 15 0.05 0.1; can be changed on --resume)")
    ap.add_argument("--perturb-min-scale", type=float, default=None, metavar="F",
                    help="each restart's --perturb sigmas times a factor drawn log-uniformly from [F, 1] "
                         "(default 1: fixed sigmas; can be changed on --resume)")
    ap.add_argument("--cascade-trust", type=float, default=None, metavar="TAU",
                    help="train refiners 2..N only on crops whose input pose is within TAU x diameter in "
                         "rotation (symmetric-aware mean point distance; loss.py); default 0 = every crop; "
                         "can be changed on --resume")
    ap.add_argument("--aux", type=float, default=0.0,
                    help="weight of the training-only dense auxiliary loss (visible mask + model coordinates "
                         "from depth, model/train/aux.py); 0 = the paper's objective alone")
    ap.add_argument("--lambda-schedule", default="paper", choices=["paper", "coarse_first", "constant"])
    ap.add_argument("--min-visib", type=float, default=0.1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--cache-mb", type=int, default=4096,
                    help="decoded-image memory cache per loader worker, MB (0 = off; a speed-up only)")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--amp", default="auto", choices=["auto", "bf16", "fp16", "off"])
    ap.add_argument("--clip", type=float, default=10.0, help="gradient-norm clip (0 = off)")
    ap.add_argument("--ckpt-every", type=int, default=500)
    ap.add_argument("--log-every", type=int, default=10)
    ap.add_argument("--resume", action="store_true", help="continue the run in --out exactly where it stopped")
    ap.add_argument("--stop-after", type=int, default=0, help="checkpoint and exit at this step (train in bursts)")
    ap.add_argument("--time-limit", type=float, default=0, help="checkpoint and exit after this many minutes")
    ap.add_argument("--backgrounds", metavar="DIR", help="folder of photographs for background replacement (AugmentConfig.background_dir, e.g. /work/backgrounds)")
    ap.add_argument("--no-augment", action="store_true", help="no augmentation at all: no photometric/in-plane/background changes, no zoom-in jitter")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    last = train(args)
    if last:
        print(json.dumps(last))
    return 0
