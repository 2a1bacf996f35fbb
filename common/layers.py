"""Layers with the Keras defaults of the reference: Glorot-uniform kernels, zero biases.

PyTorch's defaults (Kaiming-uniform with a fan-in bias) differ; the reference's learning dynamics
were tuned with Keras's, so every Dense/Conv of the model is built through these helpers.
"""
from __future__ import annotations

import torch
from torch import nn
import torch.nn.functional as F

ACTIVATIONS = {
    "elu": F.elu,
    "relu": F.relu,
    "tanh": torch.tanh,
    "silu": F.silu,
    "none": lambda x: x,
}


# the same functions overwriting their input: for fresh tensors that nothing differentiates through
ACTIVATIONS_INPLACE = {
    "elu": F.elu_,
    "relu": F.relu_,
    "tanh": torch.tanh_,
    "silu": lambda x: F.silu(x, inplace=True),
    "none": lambda x: x,
}


def get_act(name: str, inplace: bool = False):
    if name not in ACTIVATIONS:
        raise ValueError(f"unknown activation {name!r} (known: {', '.join(ACTIVATIONS)})")
    return (ACTIVATIONS_INPLACE if inplace else ACTIVATIONS)[name]


def keras_init_(module: nn.Module) -> nn.Module:
    """Glorot-uniform weight, zero bias (Keras Dense/Conv2D/Conv2DTranspose defaults).

    torch's xavier_uniform_ uses fan_in + fan_out of the receptive field, which is symmetric in
    in/out channels, so it gives Keras's bound for transposed convolutions too."""
    nn.init.xavier_uniform_(module.weight)
    if module.bias is not None:
        nn.init.zeros_(module.bias)
    return module


def dense(inp: int, out: int, bias: bool = True) -> nn.Linear:
    return keras_init_(nn.Linear(inp, out, bias=bias))


def conv(inp: int, out: int, kernel: int, stride: int) -> nn.Conv2d:
    return keras_init_(nn.Conv2d(inp, out, kernel, stride))            # padding 0 = Keras 'valid'


def deconv(inp: int, out: int, kernel: int, stride: int) -> nn.ConvTranspose2d:
    return keras_init_(nn.ConvTranspose2d(inp, out, kernel, stride))   # out = (in - 1) * s + k


def l2_normalize(x: torch.Tensor, dim: int = -1, eps: float = 1e-12) -> torch.Tensor:
    """tf.math.l2_normalize: x / sqrt(max(sum(x^2), eps))."""
    return x * torch.rsqrt(x.pow(2).sum(dim, keepdim=True).clamp_min(eps))
