"""The convolutional image encoder (reference section 2.2) and the observation preprocessing."""
from __future__ import annotations

import torch
from torch import nn

from .layers import conv, get_act


def preprocess_image(image: torch.Tensor) -> torch.Tensor:
    """uint8 (..., H, W, 3) -> float (..., 3, H, W) in [-0.5, 0.5] (`uint8 / 255 - 0.5`).

    The permute of a channels-last uint8 array gives a channels_last-strided NCHW tensor, which
    is what oneDNN/cuDNN convolutions prefer, so no copy is forced here."""
    if image.dtype != torch.uint8:
        raise TypeError(f"image: expected uint8, got {image.dtype}")
    if image.ndim < 3 or image.shape[-1] != 3:
        raise ValueError(f"image: expected (..., H, W, 3), got shape {tuple(image.shape)}")
    x = image.movedim(-1, -3).float()               # a new tensor: the in-place ops below are safe
    return x.div_(255.0).sub_(0.5)


def encoder_out_size(image_size: int, kernels: tuple[int, ...]) -> int:
    size = image_size
    for k in kernels:
        size = (size - k) // 2 + 1
        if size < 1:
            raise ValueError(f"encoder kernels {kernels} do not fit a {image_size}px image")
    return size


class ConvEncoder(nn.Module):
    """Conv k x stride 2, 'valid' padding, depth * 2^i channels, activation after every layer.

    At DMC sizes (depth 48, kernels 4,4,4,4) a 64x64 image goes 64->31->14->6->2 and the output
    has 2*2*384 = 1536 dims."""

    def __init__(self, depth: int = 48, kernels: tuple[int, ...] = (4, 4, 4, 4), act: str = "elu",
                 image_size: int = 64):
        super().__init__()
        self.act, self.act_ = get_act(act), get_act(act, inplace=True)
        chans = [3] + [depth * 2 ** i for i in range(len(kernels))]
        self.convs = nn.ModuleList(conv(chans[i], chans[i + 1], k, 2) for i, k in enumerate(kernels))
        # NHWC kernels and activations: ~30% faster oneDNN convolutions on CPU, preferred by cuDNN
        self.convs.to(memory_format=torch.channels_last)
        side = encoder_out_size(image_size, tuple(kernels))
        self.image_size = image_size
        self.out_dim = chans[-1] * side * side

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """image: float (..., 3, H, W), already preprocessed -> (..., out_dim)."""
        lead = image.shape[:-3]
        x = image.reshape(-1, *image.shape[-3:]).contiguous(memory_format=torch.channels_last)
        # without autograd (the EMA target, the edge) the activation overwrites the fresh conv
        # output: the same values, one large allocation less per layer
        act = self.act if torch.is_grad_enabled() else self.act_
        for layer in self.convs:
            x = act(layer(x))
        return x.reshape(*lead, self.out_dim)
