"""``TrainConfig``: the typed training hyper-parameters of a run, stored in its ``state.pt`` (as the JSON
string ``hparams``, the form runs have always stored) and in ``config.json``.

Runs written before a field existed load with that field's default, which is what those runs trained
with (e.g. ``perturb`` = the default noise, ``optim`` = ranger); unknown keys are ignored.
"""

from __future__ import annotations

import json
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from crt6d.model.train.loss import PAPER_GAMMA_WEIGHTS
from crt6d.model.train.perturb import DEFAULT_NOISE

DEFAULT_ITERS = 20000  # --iters of a new run

# options a --resume may change (training only; the network and the data stay the run's)
RESUMABLE = ("refine_from_gt", "perturb", "perturb_min_scale", "cascade_trust", "gamma_weights", "object_appearance")


class TrainConfig(BaseModel):
    model_config = ConfigDict(extra="ignore", frozen=True)

    data: list[str] = Field(description="BOP dataset folders")
    data_weights: list[float] | None = Field(None, description="share of each dataset in the batches")
    preset: str = "cpu"
    init: str | None = Field(None, description="checkpoint the weights started from")
    reinit: list[str] | None = None
    freeze: list[str] | None = None
    freeze_backbone_stages: int = 0
    iters: int = DEFAULT_ITERS
    batch: int = 32
    lr: float = 1e-4
    optim: Literal["ranger", "adamw"] = "ranger"
    alpha: float = 3.0
    lambda_schedule: Literal["paper", "coarse_first", "constant"] = "paper"
    seed: int = 0
    amp: Literal["auto", "bf16", "fp16", "off"] = "auto"
    min_visib: float = 0.1
    augment: bool = True
    aux: float = 0.0
    refine_from_gt: float = 0.0
    perturb: tuple[float, float, float] = DEFAULT_NOISE
    perturb_min_scale: float = 1.0
    cascade_trust: float = 0.0
    gamma_weights: tuple[float, float, float] = PAPER_GAMMA_WEIGHTS
    object_appearance: float = Field(0.0, ge=0.0, le=1.0,
                                     description="share of crops whose object gets a new surface appearance")

    @classmethod
    def from_args(cls, args) -> "TrainConfig":
        """A new run's config from ``crt6d train``'s arguments."""
        return cls(iters=DEFAULT_ITERS if args.iters is None else args.iters, init=args.init, batch=args.batch,
                   lr=args.lr, seed=args.seed, lambda_schedule=args.lambda_schedule, alpha=args.alpha,
                   data=args.data, data_weights=args.data_weights, amp=args.amp, preset=args.preset,
                   min_visib=args.min_visib, augment=not args.no_augment, optim=args.optim, aux=args.aux,
                   refine_from_gt=args.refine_from_gt or 0.0, reinit=args.reinit, freeze=args.freeze,
                   freeze_backbone_stages=args.freeze_backbone_stages,
                   perturb=tuple(args.perturb or DEFAULT_NOISE), perturb_min_scale=args.perturb_min_scale or 1.0,
                   cascade_trust=args.cascade_trust or 0.0,
                   gamma_weights=tuple(args.gamma_weights or PAPER_GAMMA_WEIGHTS),
                   object_appearance=args.object_appearance or 0.0)

    @classmethod
    def from_stored(cls, text: str) -> "TrainConfig":
        """The ``hparams`` JSON of a run's state (any version of this code)."""
        return cls.model_validate(json.loads(text))

    def stored(self) -> str:
        return self.model_dump_json()

    def resumed(self, args) -> "TrainConfig":
        """This run's config with the options a ``--resume`` may change, and a new ``--iters`` total
        (which stretches the schedule), taken from ``args`` where given."""
        update = {k: getattr(args, k) for k in RESUMABLE if getattr(args, k) is not None}
        if args.iters is not None:
            update["iters"] = args.iters
        return self.model_validate({**self.model_dump(), **update})
