"""The `dreamer` baseline's observation model: DreamerV2's conv decoder and reconstruction loss.

Decoder: Dense(32 * depth) on the feature, reshaped to 1x1, then transposed convs (stride 2,
'valid') with depth * 2^(n-i-2) channels and ELU, the last one to 3 channels with no activation;
kernels 5,5,6,6 give 1->5->13->30->64. The image likelihood is Normal(mean, 1) over all pixels:
loss = -mean_{b,t} sum_{c,h,w} log N(x; mean, 1) (the constant included, as in the reference).
The edge never needs it, so it lives here with its loss.
"""
from __future__ import annotations

import torch
from torch import nn

from selfdreamer.common.dists import unit_normal_nll
from selfdreamer.common.layers import deconv, dense, get_act


class ConvDecoder(nn.Module):
    def __init__(self, feat_dim: int, depth: int = 48, kernels: tuple[int, ...] = (5, 5, 6, 6),
                 act: str = "elu"):
        super().__init__()
        self.act = get_act(act)
        self.depth = depth
        self.linear = dense(feat_dim, 32 * depth)
        n = len(kernels)
        chans = [32 * depth] + [depth * 2 ** (n - i - 2) for i in range(n - 1)] + [3]
        self.deconvs = nn.ModuleList(deconv(chans[i], chans[i + 1], k, 2) for i, k in enumerate(kernels))
        size = 1
        for k in kernels:
            size = (size - 1) * 2 + k
        self.image_size = size

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        """feat (..., F) -> mean image (..., 3, S, S)."""
        lead = feat.shape[:-1]
        x = self.linear(feat).reshape(-1, 32 * self.depth, 1, 1)
        for i, layer in enumerate(self.deconvs):
            x = layer(x)
            if i < len(self.deconvs) - 1:
                x = self.act(x)
        return x.reshape(*lead, *x.shape[1:])


def image_loss(decoder: ConvDecoder, feat: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """feat (B, T, F), image (B, T, 3, H, W) preprocessed -> scalar -log p(image)."""
    mean = decoder(feat)
    assert mean.shape == image.shape, (mean.shape, image.shape)
    with torch.autocast(image.device.type, enabled=False):
        return unit_normal_nll(image, mean).sum((-3, -2, -1)).mean()
