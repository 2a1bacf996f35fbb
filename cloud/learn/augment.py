"""DreamerPro's augmentation: one continuous random shift per sequence (reference 3.1).

tfa.image.translate(bilinear, fill_mode='nearest') with delta ~ U(-max_delta, max_delta)^2 pixels,
the same for all T frames of a sequence. Here: grid_sample with bilinear interpolation and
border padding (edge replication = 'nearest' fill), sampling the output pixel x at x - delta.

The shift itself is an opaque custom op (`selfdreamer::shift`): torch.compile calls ATen's
grid_sample kernel for it instead of inductor's decomposition of grid_sample, which runs about
twice as slowly on CPU. The random draw stays outside it, in the compiled graph.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F


def random_shift(images: torch.Tensor, max_delta: float, delta: torch.Tensor | None = None) -> torch.Tensor:
    """images: float (B, T, C, H, W) -> shifted, same shape (channels-last memory). delta: optional
    (B, 2) pixels (dx, dy)."""
    assert images.ndim == 5, images.shape
    if delta is None:
        delta = (torch.rand(images.shape[0], 2, device=images.device) * 2.0 - 1.0) * max_delta
    return shift(images, delta.to(images.device, torch.float32))


def _channels_last(shape) -> tuple[int, ...]:
    """Strides of a (B, T, C, H, W) tensor whose memory is (B, T, H, W, C), as the encoder reads it."""
    B, T, C, H, W = shape
    return (T * H * W * C, H * W * C, 1, W * C, C)


@torch.library.custom_op("selfdreamer::shift", mutates_args=())
def shift(images: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    """images float (B, T, C, H, W) translated by delta (B, 2) pixels (dx, dy) -> the same shape in
    channels-last memory (the encoders' convolutions read it without a copy)."""
    B, T, C, H, W = images.shape
    # Normalised coordinates (align_corners=False): pixel centre i sits at (2i + 1) / size - 1, and
    # one pixel is 2 / size wide; output pixel x reads input x - delta (a translation by +delta).
    xs = (torch.arange(W, device=images.device, dtype=torch.float32) * 2 + 1) / W - 1
    ys = (torch.arange(H, device=images.device, dtype=torch.float32) * 2 + 1) / H - 1
    gx = xs[None, None, :] - (2.0 * delta[:, 0] / W)[:, None, None]            # (B, 1, W)
    gy = ys[None, :, None] - (2.0 * delta[:, 1] / H)[:, None, None]            # (B, H, 1)
    grid = torch.stack(torch.broadcast_tensors(gx, gy), -1)                    # (B, H, W, 2)
    grid = grid[:, None].expand(B, T, H, W, 2).reshape(B * T, H, W, 2)
    out = F.grid_sample(images.reshape(B * T, C, H, W).float(), grid, mode="bilinear",
                        padding_mode="border", align_corners=False)
    out = out.to(images.dtype).contiguous(memory_format=torch.channels_last)
    return out.as_strided((B, T, C, H, W), _channels_last(images.shape))


@shift.register_fake
def _(images: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    return images.new_empty_strided(images.shape, _channels_last(images.shape))
