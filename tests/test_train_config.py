"""TrainConfig: typed, stored as the run's hparams JSON; runs written by earlier code still load."""

import argparse
import json

import pytest

from crt6d.model.train.config import DEFAULT_ITERS, TrainConfig
from crt6d.model.train.perturb import DEFAULT_NOISE

# the hparams of a run written before --optim, --aux, --perturb, --freeze and --cascade-trust existed
OLD_RUN = {"iters": 8000, "init": None, "batch": 32, "lr": 0.0001, "seed": 0, "lambda_schedule": "paper",
           "alpha": 3.0, "data": ["/data/a"], "data_weights": None, "amp": "auto", "preset": "cpu",
           "min_visib": 0.1, "augment": True, "refine_from_gt": 0.0, "reinit": None, "something_retired": 1}


def _args(**kw):
    from crt6d.model.train.loop import main  # noqa: F401 - the parser's defaults are what a run gets

    base = dict(iters=None, init=None, batch=32, lr=1e-4, seed=0, lambda_schedule="paper", alpha=3.0,
                data=["/d"], data_weights=None, amp="auto", preset="cpu", min_visib=0.1, no_augment=False,
                optim="ranger", aux=0.0, refine_from_gt=None, reinit=None, freeze=None, freeze_backbone_stages=0,
                perturb=None, perturb_min_scale=None, cascade_trust=None, gamma_weights=None,
                object_appearance=None)
    base.update(kw)
    return argparse.Namespace(**base)


def test_old_runs_load_with_the_defaults_they_trained_with():
    hp = TrainConfig.from_stored(json.dumps(OLD_RUN))
    assert hp.iters == 8000 and hp.optim == "ranger" and hp.perturb == DEFAULT_NOISE and hp.cascade_trust == 0.0
    assert hp.freeze is None and hp.freeze_backbone_stages == 0 and hp.aux == 0.0
    assert hp.gamma_weights == (1.0, 1.0, 1.0)  # the paper's plain L1, what runs before the option used
    assert hp.object_appearance == 0.0  # no object restyling before the option
    again = TrainConfig.from_stored(hp.stored())
    assert again == hp
    assert json.loads(hp.stored())["perturb"] == list(DEFAULT_NOISE)


def test_new_run_and_resume_overrides():
    hp = TrainConfig.from_args(_args(perturb=[20, 0.05, 0.1]))
    assert hp.iters == DEFAULT_ITERS and hp.perturb == (20.0, 0.05, 0.1) and hp.refine_from_gt == 0.0
    r = hp.resumed(_args(cascade_trust=0.1, iters=30000, lr=5.0, batch=1))
    assert r.cascade_trust == 0.1 and r.iters == 30000 and r.gamma_weights == (1.0, 1.0, 1.0)
    assert hp.resumed(_args(gamma_weights=[1, 1, 5])).gamma_weights == (1.0, 1.0, 5.0)
    assert hp.resumed(_args(object_appearance=0.5)).object_appearance == 0.5
    with pytest.raises(ValueError):
        TrainConfig.from_args(_args(object_appearance=2.0))
    assert (r.lr, r.batch) == (hp.lr, hp.batch)  # only the resumable options and --iters change
    assert hp.resumed(_args()) == hp
