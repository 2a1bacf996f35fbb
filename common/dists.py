"""The distributions of the model, written out (no torch.distributions) so that every formula is visible.

All math here runs in float32, whatever dtype the networks produced (the reference casts its
distribution parameters to float32 under mixed precision too).
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F

LOG_2PI = math.log(2.0 * math.pi)
LOG_2 = math.log(2.0)
ATANH_CLIP = 0.99999997            # the reference's TanhBijector clips |y| before atanh


def gaussian_std(raw: torch.Tensor, min_std: float) -> torch.Tensor:
    """The RSSM's `sigmoid2` std: 2 * sigmoid(raw / 2) + min_std, in (min_std, 2 + min_std)."""
    return 2.0 * torch.sigmoid(raw.float() / 2.0) + min_std


def normal_log_prob(x: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """Elementwise log N(x; mean, std^2) (not summed)."""
    z = (x - mean) / std
    return -0.5 * z * z - torch.log(std) - 0.5 * LOG_2PI


def unit_normal_nll(x: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
    """-log N(x; mean, 1) elementwise: the reference's `mse` heads (constant included, as TFP does)."""
    d = x.float() - mean.float()
    return 0.5 * d * d + 0.5 * LOG_2PI


def diag_gaussian_kl(mean_q, std_q, mean_p, std_p) -> torch.Tensor:
    """KL(N(mean_q, std_q) || N(mean_p, std_p)) summed over the last axis (MultivariateNormalDiag)."""
    var_ratio = (std_q / std_p) ** 2
    diff = (mean_q - mean_p) / std_p
    return 0.5 * (var_ratio + diff * diff - 1.0 - torch.log(var_ratio)).sum(-1)


def diag_gaussian_entropy(std: torch.Tensor) -> torch.Tensor:
    return (torch.log(std) + 0.5 * (1.0 + LOG_2PI)).sum(-1)


def tanh_log_det(x: torch.Tensor) -> torch.Tensor:
    """log |d tanh(x) / dx| = 2 (log 2 - x - softplus(-2x)), stable for large |x|."""
    return 2.0 * (LOG_2 - x - F.softplus(-2.0 * x))


class TanhNormal:
    """Normal(mean, std) pushed through tanh, independent over the last (action) axis.

    Mirrors the reference's TransformedDistribution(Normal, TanhBijector) wrapped in SampleDist:
    `mode()` is the most likely of n samples and `entropy()` is -mean log p over n samples. A
    sample's log-prob is evaluated at its own pre-tanh value (TFP's bijector cache does the same),
    so it needs no atanh and its gradient is exact."""

    def __init__(self, mean: torch.Tensor, std: torch.Tensor):
        self.mean = mean.float()
        self.std = std.float()

    def _pre(self, n: int | None, generator: torch.Generator | None = None) -> torch.Tensor:
        shape = self.mean.shape if n is None else (n, *self.mean.shape)
        eps = torch.randn(shape, device=self.mean.device, dtype=self.mean.dtype, generator=generator)
        return self.mean + self.std * eps

    def _log_prob_pre(self, x: torch.Tensor) -> torch.Tensor:
        return (normal_log_prob(x, self.mean, self.std) - tanh_log_det(x)).sum(-1)

    def rsample(self, generator: torch.Generator | None = None) -> torch.Tensor:
        """A reparameterised sample in (-1, 1) (from torch's global RNG, or `generator`)."""
        return torch.tanh(self._pre(None, generator))

    def log_prob(self, action: torch.Tensor) -> torch.Tensor:
        y = action.float().clamp(-ATANH_CLIP, ATANH_CLIP)
        return self._log_prob_pre(torch.atanh(y))

    def entropy(self, n: int) -> torch.Tensor:
        """Monte-Carlo entropy -mean_n log p(y_n) from n reparameterised samples y = tanh(x).

        With x = mean + std * eps, log N(x; mean, std) = -eps^2/2 - log std - log(2 pi)/2 exactly,
        so only the tanh log-det needs the n-fold broadcast. Same estimate and gradient as
        evaluating the full log-prob per sample (the reference's SampleDist.entropy), about half
        the work."""
        eps = torch.randn((n, *self.mean.shape), device=self.mean.device, dtype=self.mean.dtype)
        x = self.mean + self.std * eps
        base = 0.5 * (eps * eps).mean(0) + torch.log(self.std) + 0.5 * LOG_2PI
        return (base + tanh_log_det(x).mean(0)).sum(-1)

    @torch.no_grad()
    def mode(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """The sample with the highest log-prob among n (the reference's SampleDist.mode); the n
        draws from torch's global RNG, or `generator`."""
        x = self._pre(n, generator)                        # (n, ..., A)
        best = self._log_prob_pre(x).argmax(0)             # (...)
        index = best[None, ..., None].expand(1, *x.shape[1:])
        return torch.tanh(torch.gather(x, 0, index)[0])
