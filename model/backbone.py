"""ResNet backbone and the 4-level feature pyramid (s/4, s/8, s/16, s/32) projected to d_model.

torchvision's ResNet-18/34/50 is used from scratch unless ImageNet weights are found on disk
(``pretrained`` = a file path, or ``"auto"`` = the torch hub cache); nothing is ever downloaded.
Each level gets a 1x1 conv + GroupNorm(32) projection (Deformable-DETR practice). Input images are
RGB in [0, 1]; ImageNet mean/std normalisation happens inside.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import torch
import torchvision
from torch import nn

log = logging.getLogger(__name__)

_CHANNELS = {"resnet18": (64, 128, 256, 512), "resnet34": (64, 128, 256, 512), "resnet50": (256, 512, 1024, 2048)}
_HUB_FILES = {"resnet18": "resnet18-f37072fd.pth", "resnet34": "resnet34-b627a593.pth", "resnet50": "resnet50-0676ba61.pth"}


def _find_weights(name: str, pretrained: str | None) -> Path | None:
    if not pretrained:
        return None
    if pretrained != "auto":
        return Path(pretrained)
    hub = Path(os.environ.get("TORCH_HOME", Path.home() / ".cache" / "torch")) / "hub" / "checkpoints" / _HUB_FILES[name]
    return hub if hub.exists() else None


class Backbone(nn.Module):
    def __init__(self, name: str = "resnet34", d_model: int = 256, n_levels: int = 4, pretrained: str | None = None) -> None:
        super().__init__()
        if name not in _CHANNELS:
            raise ValueError(f"unknown backbone {name!r}")
        net = getattr(torchvision.models, name)(weights=None)
        path = _find_weights(name, pretrained)
        if path is not None:
            if not path.exists():
                raise FileNotFoundError(f"backbone weights {path} not found")
            state = torch.load(path, map_location="cpu", weights_only=True)
            net.load_state_dict(state)
            log.info("loaded ImageNet weights for %s from %s", name, path)
        self.stem = nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool)
        self.layers = nn.ModuleList([net.layer1, net.layer2, net.layer3, net.layer4])
        self.n_levels = n_levels
        chans = _CHANNELS[name]
        self.proj = nn.ModuleList([
            nn.Sequential(nn.Conv2d(c, d_model, 1), nn.GroupNorm(32 if d_model % 32 == 0 else 8, d_model))
            for c in chans[4 - n_levels:]
        ])
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        """images [B,3,s,s] RGB in [0,1] -> n_levels maps [B,d_model,s/2^(l+1),...] (finest first)."""
        x = self.stem((images - self.mean.to(images.dtype)) / self.std.to(images.dtype))
        feats = []
        for layer in self.layers:
            x = layer(x)
            feats.append(x)
        feats = feats[4 - self.n_levels:]
        return [p(f) for p, f in zip(self.proj, feats)]
