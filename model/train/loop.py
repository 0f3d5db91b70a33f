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

from crt6d.model.train.config import DEFAULT_ITERS, TrainConfig  # noqa: F401  (DEFAULT_ITERS: the --iters help)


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


class Trainer:
    """One training run, in parts: :meth:`build` (or resume) the model, optimiser and data,
    :meth:`step` one batch, :meth:`log` a row, :meth:`save` a checkpoint, :meth:`run` them all."""

    def __init__(self, args) -> None:
        import torch

        from crt6d.model.inference import resolve_device

        self.args = args
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.device = resolve_device(args.device, local_rank=int(os.environ.get("LOCAL_RANK", "0")))
        if self.world > 1:
            import torch.distributed as dist

            dist.init_process_group("nccl" if self.device.type == "cuda" else "gloo")
            if self.device.type == "cuda":
                torch.cuda.set_device(self.device)
        if args.threads:
            torch.set_num_threads(args.threads)
        self.out = Path(args.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.state_path = self.out / "state.pt"
        self.log_path = self.out / "log.csv"
        state = self._read_state()
        self._build_config(state)
        self._build_model()
        self._build_optimiser()
        self.step_no = 0
        if state is not None:
            self._resume(state)
        self._build_data()
        self._open_log(resumed=state is not None)

    # ------------------------------------------------------------------------------------------ build
    def _read_state(self):
        import torch

        if self.args.resume and self.state_path.exists():
            return torch.load(self.state_path, map_location="cpu", weights_only=True)
        if self.args.resume and self.rank == 0:
            print(f"crt6d train: --resume but no {self.state_path}; starting fresh", file=sys.stderr)
        return None

    def _build_config(self, state) -> None:
        """Model config, object set and TrainConfig: the run's (resume), the --init checkpoint's, or new."""
        from crt6d.model.config import ModelConfig, get_preset
        from crt6d.model.objects import ObjectSet

        args = self.args
        self.init = None
        if state is not None:
            self.config = ModelConfig.from_stored_json(state["config"])
            obj_meta = json.loads(state["objects_meta"])
            self.objects = ObjectSet.from_dict(obj_meta, {k: v.numpy() for k, v in state["objects_arrays"].items()})
            self.hp = TrainConfig.from_stored(state["hparams"]).resumed(args)
            return
        if args.init:
            from crt6d.model.checkpoint import load_checkpoint

            self.init = load_checkpoint(args.init)
            self.config, self.objects = self.init.config, self.init.objects
            if args.override:  # e.g. '{"head_activation": "layernorm_gelu"}' with --reinit for the changed parts
                self.config = self.config.with_overrides(**json.loads(args.override))
        else:
            overrides = json.loads(args.override) if args.override else {}
            self.config = get_preset(args.preset, **overrides)
            self.objects = build_objects(args.models or _find_models(args.data), self.config.n_keypoints)
        self.hp = TrainConfig.from_args(args)

    def _build_model(self) -> None:
        import torch

        from crt6d.model.backbone import backbone_stage_prefixes
        from crt6d.model.network import build_model
        from crt6d.model.train.loss import PoseLoss

        hp, config, device = self.hp, self.config, self.device
        torch.manual_seed(hp.seed)
        model = build_model(config, self.objects)
        if self.init is not None:  # fine-tune: weights only, fresh optimiser
            fresh = tuple(self.args.reinit or ())
            keep = {k: v for k, v in self.init.model.state_dict().items() if not k.startswith(fresh)}
            if config.share_refiners and len(self.init.model.refiners) > 1:  # the shared refiner starts as refiner 1
                from crt6d.model.checkpoint import first_refiner_only
                keep = first_refiner_only(keep)
            missing, unexpected = model.load_state_dict(keep, strict=False)
            wanted = [k for k in model.state_dict() if k.startswith(fresh)]
            if unexpected or sorted(missing) != sorted(wanted):
                raise SystemExit(f"crt6d train: --init {self.args.init} does not fit the model: missing "
                                 f"{sorted(set(missing) - set(wanted))[:5]}, unexpected {unexpected[:5]}")
        self.frozen = tuple(hp.freeze or ()) + backbone_stage_prefixes(config.backbone, hp.freeze_backbone_stages)
        for name, p in model.named_parameters():
            if name.startswith(self.frozen):
                p.requires_grad_(False)
        if self.frozen and not any(p.requires_grad for p in model.parameters()):
            raise SystemExit(f"crt6d train: --freeze {' '.join(self.frozen)} leaves nothing to train")
        self.model = model.to(device).to(memory_format=torch.channels_last)
        self.loss_fn = PoseLoss(self.objects, alpha=hp.alpha, trust=hp.cascade_trust,
                                gamma_weights=hp.gamma_weights).to(device)
        self.aux_head = self.aux_loss = None
        self.aux_stride = 0
        self.train_net = self.model
        if hp.aux > 0:
            from crt6d.model.train.aux import STRIDE
            from crt6d.model.train.aux import AuxHead, AuxLoss, TrainNet

            if config.n_levels < 3:
                raise SystemExit("crt6d train: --aux needs n_levels >= 3 (it reads the s/8 and s/16 maps)")
            self.aux_stride = STRIDE
            self.aux_head = AuxHead(config.d_model).to(device).to(memory_format=torch.channels_last)
            self.aux_loss = AuxLoss([len(sy) > 1 for sy in self.objects.symmetries]).to(device)
            self.train_net = TrainNet(self.model, self.aux_head)

    def _build_optimiser(self) -> None:
        import torch

        from crt6d.model.train.ranger import Ranger

        hp = self.hp
        params = [p for p in self.train_net.parameters() if p.requires_grad]
        if hp.optim == "adamw":
            self.opt = torch.optim.AdamW(params, lr=hp.lr, weight_decay=0.0)
        else:
            self.opt = Ranger(params, lr=hp.lr)
        iters = hp.iters
        anneal_from = int(0.85 * iters)

        def lr_factor(step: int) -> float:
            if step < anneal_from:
                return 1.0
            return 0.5 * (1 + math.cos(math.pi * min(1.0, (step - anneal_from) / max(1, iters - anneal_from))))

        self.sched = torch.optim.lr_scheduler.LambdaLR(self.opt, lr_factor)

    def _resume(self, state) -> None:
        import torch

        self.model.load_state_dict(state["model"])
        if self.aux_head is not None:
            self.aux_head.load_state_dict(state["aux"])
        self.opt.load_state_dict(state["optim"])
        self.sched.load_state_dict(state["sched"])
        self.step_no = int(state["step"])
        torch.set_rng_state(state["rng"])

    def _build_data(self) -> None:
        import numpy as np
        import torch
        from torch.utils.data import DataLoader

        from crt6d.model.data.bop import BopDataset
        from crt6d.model.data.dataset import EpochSampler, SampleConfig, TrainSamples, _worker_init

        args, hp, device = self.args, self.hp, self.device
        self.net = self.train_net
        if self.world > 1:
            self.net = torch.nn.parallel.DistributedDataParallel(
                self.train_net, device_ids=[device.index] if device.type == "cuda" else None, find_unused_parameters=True)
        datasets = [BopDataset(d) for d in hp.data]
        sample_cfg = SampleConfig(input_size=self.config.input_size, min_visib_fract=hp.min_visib,
                                  aux_stride=self.aux_stride)
        sample_cfg = dataclasses.replace(sample_cfg, augment=dataclasses.replace(
            sample_cfg.augment, background_dir=getattr(args, "backgrounds", None),
            p_object_appearance=hp.object_appearance))
        if not hp.augment:
            sample_cfg = dataclasses.replace(sample_cfg, augment=None, zoom=None)
        samples = TrainSamples(datasets, self.objects, sample_cfg, seed=hp.seed, cache_mb=args.cache_mb)
        weights = None
        if hp.data_weights:
            d = samples.dataset_index()
            counts = np.bincount(d, minlength=len(datasets)).astype(np.float64)
            w = np.asarray(hp.data_weights, np.float64)
            weights = w[d] / np.maximum(counts[d], 1.0)
        base = EpochSampler(len(samples), seed=hp.seed, weights=weights)
        sampler = StreamSampler(base, start=self.step_no * hp.batch * self.world, rank=self.rank, world=self.world)
        self.loader = DataLoader(samples, batch_size=hp.batch, sampler=sampler, num_workers=args.workers,
                                 persistent_workers=args.workers > 0,
                                 worker_init_fn=_worker_init if args.workers > 0 else None,
                                 prefetch_factor=4 if args.workers > 0 else None, drop_last=True)
        self.amp = _amp_dtype(hp.amp, device)
        self.scaler = torch.amp.GradScaler(device.type, enabled=self.amp is torch.float16)

    # ------------------------------------------------------------------------------------------ logging
    def _open_log(self, resumed: bool) -> None:
        """config.json, and log.csv's header (re-headed when a resume logs other columns)."""
        n_t = self.config.n_refiners + 1
        self.n_t = n_t
        self.fields = (["step", "lr", "lambda", "loss", "crops_per_s"] + [f"L{i}" for i in range(n_t)]
                       + [f"re{i}_deg" for i in range(n_t)] + [f"te{i}_mm" for i in range(n_t)]
                       + (["aux_mask", "aux_xyz"] if self.hp.aux > 0 else [])
                       + ([f"trusted{i}" for i in range(2, n_t)] if self.hp.cascade_trust > 0 else []))
        if self.rank != 0:
            return
        (self.out / "config.json").write_text(json.dumps({"model": self.config.model_dump(),
                                                           "train": self.hp.model_dump(mode="json"),
                                                           "objects": self.objects.obj_ids}, indent=2))
        if not resumed or not self.log_path.exists():
            with open(self.log_path, "w", newline="") as f:
                csv.writer(f).writerow(self.fields)
            return
        with open(self.log_path, newline="") as f:
            header = next(csv.reader(f), [])
        if header != self.fields:  # e.g. --cascade-trust turned on at resume
            with open(self.log_path, newline="") as f:
                old_rows = list(csv.DictReader(f))
            with open(self.log_path, "w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=self.fields, extrasaction="ignore", restval="")
                w.writeheader()
                w.writerows(old_rows)

    def log(self, b, outp, parts: dict, lam: float, loss_value: float, crops: int, dt: float) -> dict:
        """One log row (rotation / translation error per iteration, loss parts); written by rank 0."""
        import torch

        from crt6d.model import geometry as G

        n_t = self.n_t
        with torch.no_grad():
            R_gt, t_gt = b["R"].to(self.device), b["t"].to(self.device)
            re = G.rotation_angle_deg(outp.R.detach().float(), R_gt[:, None].float()).mean(0)
            te = (outp.t.detach().float() - t_gt[:, None].float()).norm(dim=-1).mean(0)
        row = {"step": self.step_no, "lr": self.sched.get_last_lr()[0], "lambda": lam, "loss": loss_value,
               "crops_per_s": crops * self.world / max(dt, 1e-9)}
        row.update({f"L{i}": float(parts["L"][i]) for i in range(n_t)})
        row.update({f"re{i}_deg": float(re[i]) for i in range(n_t)})
        row.update({f"te{i}_mm": float(te[i]) for i in range(n_t)})
        if self.aux_head is not None:
            row.update({k: float(parts[k]) for k in ("aux_mask", "aux_xyz")})
        if self.hp.cascade_trust > 0:
            row.update({f"trusted{i}": float(parts["trusted"][i]) for i in range(2, n_t)})
        if self.rank == 0:
            with open(self.log_path, "a", newline="") as f:
                csv.writer(f).writerow([row[k] for k in self.fields])
            if self.bar is not None:
                self.bar.set_postfix_str(f"loss {row['loss']:.3f} | re " + "/".join(f"{float(x):.0f}" for x in re)
                                         + "° | te " + "/".join(f"{float(x):.0f}" for x in te)
                                         + f" mm | {row['crops_per_s']:.0f} crops/s")
        return row

    # ------------------------------------------------------------------------------------------- step
    def step(self, b):
        """One optimiser step on batch ``b``; returns (outputs, loss parts, lambda, loss value)."""
        import torch

        from crt6d.model.train.loss import lambda_at
        from crt6d.model.train.perturb import perturb_poses

        hp, device, config = self.hp, self.device, self.config
        imgs = b["image"].to(device, non_blocking=True).contiguous(memory_format=torch.channels_last)
        idx, box, K = b["obj_idx"].to(device), b["box"].to(device), b["K"].to(device)
        R_gt, t_gt, g_gt = b["R"].to(device), b["t"].to(device), b["gamma"].to(device)
        lam = lambda_at(self.step_no, hp.iters, config.n_refiners, hp.lambda_schedule)
        restart = None
        if hp.refine_from_gt > 0 and config.n_refiners > 0:
            gen = torch.Generator().manual_seed(hp.seed * 1_000_003 + self.step_no * self.world + self.rank)
            mask = torch.rand(imgs.shape[0], generator=gen) < hp.refine_from_gt
            Rp, tp = perturb_poses(R_gt.float(), t_gt.float(), box.float(), K.float(), config.input_size, gen,
                                   *hp.perturb, min_scale=hp.perturb_min_scale)
            restart = (Rp, tp, mask.to(device))
        with torch.autocast(device.type, dtype=self.amp or torch.float32, enabled=self.amp is not None):
            outp = self.net(imgs, idx, box, K, restart=restart) if restart is not None else self.net(imgs, idx, box, K)
        if self.aux_head is not None:
            outp, aux_pred = outp
        loss, parts = self.loss_fn(outp, R_gt, g_gt, idx, lam)
        if self.aux_head is not None:
            la, aux_parts = self.aux_loss(aux_pred, b["aux_mask"].to(device), b["xyz"].to(device),
                                          b["xyz_weight"].to(device), idx, b["aux_mask_weight"].to(device))
            loss = loss + hp.aux * la
            parts.update(aux_parts)
        self.opt.zero_grad(set_to_none=True)
        self.scaler.scale(loss).backward()
        if self.args.clip > 0:
            self.scaler.unscale_(self.opt)
            torch.nn.utils.clip_grad_norm_(self.train_net.parameters(), self.args.clip)
        self.scaler.step(self.opt)
        self.scaler.update()
        self.sched.step()
        self.step_no += 1
        loss_value = loss.item()
        if not math.isfinite(loss_value):
            raise FloatingPointError(f"loss became {loss_value} at step {self.step_no}")
        return outp, parts, lam, loss_value

    # ------------------------------------------------------------------------------------- checkpoint
    def save(self) -> None:
        """state.pt (everything a resume needs; written atomically) and the servable model.safetensors."""
        if self.rank != 0:
            return
        import torch

        from crt6d.model.checkpoint import save_checkpoint

        obj_meta, arrays = self.objects.to_dict()
        st = {"model": self.model.state_dict(), "optim": self.opt.state_dict(), "sched": self.sched.state_dict(),
              "step": self.step_no, "rng": torch.get_rng_state(), "config": self.config.model_dump_json(),
              "objects_meta": json.dumps(obj_meta),
              "objects_arrays": {k: torch.from_numpy(v) for k, v in arrays.items()}, "hparams": self.hp.stored()}
        if self.aux_head is not None:
            st["aux"] = self.aux_head.state_dict()
        tmp = self.state_path.with_suffix(".tmp")
        torch.save(st, tmp)
        os.replace(tmp, self.state_path)
        save_checkpoint(self.out / "model.safetensors", self.model, self.config, self.objects,
                        extra={"step": self.step_no, "iters": self.hp.iters, "data": self.hp.data,
                               "preset": self.hp.preset})

    # -------------------------------------------------------------------------------------------- run
    def run(self) -> dict:
        args, hp = self.args, self.hp
        iters = hp.iters
        try:
            from tqdm import tqdm
            self.bar = tqdm(total=iters, initial=self.step_no, disable=self.rank != 0 or args.quiet,
                            dynamic_ncols=True, desc="train")
        except ImportError:  # pragma: no cover
            self.bar = None
        self.train_net.train()
        for name, module in self.model.named_modules():  # frozen parts keep their BatchNorm statistics
            if (name + ".").startswith(self.frozen):
                module.eval()
        it = iter(self.loader)
        t_log, n_log = time.perf_counter(), 0
        last = {}
        t_start = time.monotonic()
        stop_at = min(iters, args.stop_after) if args.stop_after else iters
        while self.step_no < stop_at:
            b = next(it)
            outp, parts, lam, loss_value = self.step(b)
            n_log += b["image"].shape[0]
            if self.step_no % args.log_every == 0 or self.step_no == iters:
                last = self.log(b, outp, parts, lam, loss_value, n_log, time.perf_counter() - t_log)
                t_log, n_log = time.perf_counter(), 0
            if self.bar is not None:
                self.bar.update(1)
            out_of_time = args.time_limit and (time.monotonic() - t_start) > 60 * args.time_limit
            if self.step_no % args.ckpt_every == 0 or self.step_no == stop_at or out_of_time:
                self.save()
            if out_of_time:
                if self.rank == 0:
                    print(f"crt6d train: time limit reached at step {self.step_no}; continue with --resume",
                          file=sys.stderr)
                break
        if self.bar is not None:
            self.bar.close()
        if self.world > 1:
            import torch.distributed as dist

            dist.destroy_process_group()
        return last


def train(args) -> dict:
    """Build (or resume) the run in ``args.out`` and train it; returns the last log row."""
    return Trainer(args).run()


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
    ap.add_argument("--object-appearance", type=float, default=None, metavar="P",
                    help="share of crops whose object, under its mask_visib, gets a new surface appearance "
                         "(gain, tone curve, shading, texture, highlights; AugmentConfig.p_object_appearance; default 0)")
    ap.add_argument("--gamma-weights", type=float, nargs=3, default=None, metavar=("WX", "WY", "WZ"),
                    help="weights of the three components of the position loss |gamma - gamma_gt| (default "
                         "1 1 1, the paper's plain L1); WZ > 1 pulls harder on depth, which the plain L1 "
                         "under-weighs against ADD (loss.py); can be changed on --resume")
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
