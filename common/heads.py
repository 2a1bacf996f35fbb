"""MLP heads on the RSSM feature: reward and critic (Normal(out, 1)) and the tanh-normal actor."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .dists import TanhNormal
from .layers import dense, get_act


class MLP(nn.Module):
    """`layers` x Dense(units, act), then a linear output of `out` units (reference MLP + DistLayer).

    With out == 1 the trailing axis is dropped: reward and value heads return (...,)."""

    def __init__(self, inp: int, out: int, layers: int, units: int, act: str = "elu"):
        super().__init__()
        self.act = get_act(act)
        sizes = [inp] + [units] * layers
        self.hidden = nn.ModuleList(dense(sizes[i], sizes[i + 1]) for i in range(layers))
        self.out = dense(sizes[-1], out)
        self.squeeze = out == 1

    def trunk(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self.hidden:
            x = self.act(layer(x))
        return x

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.out(self.trunk(x))
        return y.squeeze(-1) if self.squeeze else y


class ActorHead(nn.Module):
    """Tanh-normal policy: mean = s * tanh(mu / s), std = softplus(raw + init_std) + min_std.

    Two separate output layers (mean and std) read the last hidden layer, as in the reference."""

    def __init__(self, inp: int, action_dim: int, layers: int, units: int, act: str = "elu",
                 min_std: float = 0.1, init_std: float = 0.0, mean_scale: float = 5.0,
                 mode_samples: int = 100):
        super().__init__()
        self.act = get_act(act)
        sizes = [inp] + [units] * layers
        self.hidden = nn.ModuleList(dense(sizes[i], sizes[i + 1]) for i in range(layers))
        self.mean = dense(sizes[-1], action_dim)
        self.std = dense(sizes[-1], action_dim)
        self.min_std, self.init_std, self.mean_scale = min_std, init_std, mean_scale
        self.mode_samples = mode_samples
        self.action_dim = action_dim

    def forward(self, feat: torch.Tensor) -> TanhNormal:
        x = feat
        for layer in self.hidden:
            x = self.act(layer(x))
        mu = self.mean(x).float()
        raw = self.std(x).float()
        mean = self.mean_scale * torch.tanh(mu / self.mean_scale)
        std = F.softplus(raw + self.init_std) + self.min_std
        return TanhNormal(mean, std)
