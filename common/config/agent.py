"""The learning algorithm: which method, its losses, and the optimisers."""
import math
from dataclasses import dataclass, field

from .errors import ConfigError

ALGOS = ("selfdreamer", "dreamerpro", "dreamer", "tpc")
ACT_REDUCTIONS = ("mean", "sum")


def _refuse(key: str, message: str):
    raise ConfigError(f"{key}: {message}")


@dataclass(frozen=True)
class ProtoConfig:                     # DreamerPro's SwAV-style prototypes (reference section 3)
    num_prototypes: int = 2500
    dim: int = 32
    temperature: float = 0.1
    sinkhorn_eps: float = 0.0125
    sinkhorn_iters: int = 3
    warm_up: int = 1                   # steps at each sequence's start dropped from swav, temp and ACT
    ema_tau: float = 0.05
    freeze_iters: int = 10000          # world-model updates with frozen prototypes
    aug_max_delta: float = 3.0         # random shift, pixels


@dataclass(frozen=True)
class ActConfig:                       # SelfDreamer's action-transition dual prototypes (Eqs. 3-6)
    num_prototypes: int = 16           # k (the paper does not give it; see cloud/learn/losses/README.md)
    # the weight on both -J_A and -J_T in the world model's loss (times scale_action / scale_transition):
    # 1 puts ACT's pull on the RSSM at a few percent of DreamerPro's terms at the paper's batch
    # (`selfdreamer-bench loss-scale --act-scales`); a finite number >= 0, 0 switches ACT off
    scale: float = 1.0
    scale_action: float = 1.0          # weight of -J_A (times scale)
    scale_transition: float = 1.0      # weight of -J_T (times scale)
    lr: float = 0.0                    # Adam lr of both prototype sets; 0 = optim.model_lr
    # "mean": each sum of Eqs. 4 and 6 divided by its number of terms (O(1), like the KL and reward
    # means); "sum": the paper's literal sums, e.g. J_T's world-model term N = 2B(T-1) = 5000 times
    # its mean at the paper's batch (cloud/learn/losses/README.md; selfdreamer-bench loss-scale)
    reduction: str = "mean"

    def __post_init__(self):
        if isinstance(self.scale, bool) or not isinstance(self.scale, (int, float)) \
                or not math.isfinite(self.scale) or self.scale < 0:
            _refuse("agent.act.scale", f"{self.scale!r} is not a weight (allowed: a finite number >= 0)")
        if self.reduction not in ACT_REDUCTIONS:
            _refuse("agent.act.reduction", f"{self.reduction!r} is not a choice "
                                           f"(allowed: {', '.join(ACT_REDUCTIONS)})")


@dataclass(frozen=True)
class KLConfig:
    balance: float = 0.8
    free: float = 1.0
    free_avg: bool = True


@dataclass(frozen=True)
class TPCConfig:
    perturb_std: float = 0.2
    scale_tpc: float = 1.0
    scale_csc: float = 0.1
    scale_spc: float = 1.0


@dataclass(frozen=True)
class OptimConfig:
    model_lr: float = 3e-4
    actor_lr: float = 8e-5
    critic_lr: float = 8e-5
    eps: float = 1e-5
    clip: float = 100.0
    weight_decay: float = 1e-6         # multiplicative, every parameter, before the Adam step


@dataclass(frozen=True)
class LossScales:
    swav: float = 1.0
    temp: float = 1.0
    # 0: DreamerPro's standard-DMC runs (its `norm_off` config). Its natural-background runs keep
    # its default 1; our Table 4 plan sets that (benchmarks/reproduce/plan.py NATURAL), not this default
    norm: float = 0.0
    kl: float = 1.0
    # 1: standard DMC. DreamerPro's (and TPC's, Dreamer's) natural-background runs use 1000 (its
    # `reward_1000` config); again the Table 4 plan sets it, not this default
    reward: float = 1.0
    image: float = 1.0                 # dreamer baseline


@dataclass(frozen=True)
class BehaviorConfig:
    horizon: int = 15
    gamma: float = 0.99
    lam: float = 0.95
    actor_ent: float = 1e-4
    slow_target_update: int = 100
    entropy_samples: int = 100         # (the eval mode's sample count is model.actor.mode_samples)


@dataclass(frozen=True)
class AgentConfig:
    algo: str = "selfdreamer"
    # true: at a masked step (frame padded, batch key "kept" False) the RSSM's posterior is its
    # prior, so a padded frame updates nothing (common/rssm.py observe); false: Algorithm 1 as is
    mask_aware: bool = False
    proto: ProtoConfig = field(default_factory=ProtoConfig)
    act: ActConfig = field(default_factory=ActConfig)
    kl: KLConfig = field(default_factory=KLConfig)
    tpc: TPCConfig = field(default_factory=TPCConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    loss_scales: LossScales = field(default_factory=LossScales)
    behavior: BehaviorConfig = field(default_factory=BehaviorConfig)

    def __post_init__(self):
        if self.mask_aware and self.algo == "tpc":
            _refuse("agent.mask_aware", "true with agent.algo 'tpc' (allowed: false; TPC's losses score "
                                        "the posterior against the prior at every step, and mask_aware "
                                        "makes the two equal at masked steps)")
