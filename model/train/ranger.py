"""Ranger = RAdam (Liu et al. 2020) wrapped in Lookahead (Zhang et al. 2019), as the paper trains.

Lookahead keeps slow weights phi; every ``k`` inner steps phi <- phi + alpha (theta - phi) and the
fast weights theta are reset to phi. Defaults k = 6, alpha = 0.5 (the Ranger defaults). The slow
weights and the step counter are part of ``state_dict`` so training resumes exactly.
"""

from __future__ import annotations

import torch


class Ranger(torch.optim.Optimizer):
    def __init__(self, params, lr: float = 1e-4, betas=(0.95, 0.999), eps: float = 1e-5, weight_decay: float = 0.0,
                 k: int = 6, alpha: float = 0.5) -> None:
        if not 0.0 < alpha <= 1.0 or k < 1:
            raise ValueError("Lookahead needs 0 < alpha <= 1 and k >= 1")
        params = list(params)
        self.inner = torch.optim.RAdam(params, lr=lr, betas=betas, eps=eps, weight_decay=weight_decay)
        # share param_groups so LR schedulers act on the inner optimiser
        self.param_groups = self.inner.param_groups
        self.defaults = self.inner.defaults
        self.k, self.alpha = int(k), float(alpha)
        self.state = self.inner.state
        self._steps = 0
        self._slow = [p.detach().clone() for g in self.param_groups for p in g["params"]]

    @torch.no_grad()
    def step(self, closure=None):
        loss = self.inner.step(closure)
        self._steps += 1
        if self._steps % self.k == 0:
            fast = [p for g in self.param_groups for p in g["params"]]
            for slow, p in zip(self._slow, fast):
                slow.add_(p.detach() - slow, alpha=self.alpha)
                p.copy_(slow)
        return loss

    def zero_grad(self, set_to_none: bool = True) -> None:
        self.inner.zero_grad(set_to_none=set_to_none)

    def state_dict(self) -> dict:
        return {"inner": self.inner.state_dict(), "steps": self._steps, "slow": [s.clone() for s in self._slow],
                "k": self.k, "alpha": self.alpha}

    def load_state_dict(self, state: dict) -> None:
        self.inner.load_state_dict(state["inner"])
        self.param_groups = self.inner.param_groups
        self.state = self.inner.state
        self._steps = int(state["steps"])
        for s, v in zip(self._slow, state["slow"]):
            s.copy_(v)
