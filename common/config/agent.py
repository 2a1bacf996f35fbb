"""The learning algorithm: which method, its losses, and the optimisers."""
from dataclasses import dataclass, field

ALGOS = ("selfdreamer", "dreamerpro", "dreamer", "tpc")


@dataclass(frozen=True)
class ProtoConfig:                     # DreamerPro's SwAV-style prototypes (reference section 3)
    num_prototypes: int = 2500
    dim: int = 32
    temperature: float = 0.1
    sinkhorn_eps: float = 0.0125
    sinkhorn_iters: int = 3
    warm_up: int = 1                   # steps dropped from the swav/temp losses
    ema_tau: float = 0.05
    freeze_iters: int = 10000          # world-model updates with frozen prototypes
    aug_max_delta: float = 3.0         # random shift, pixels


@dataclass(frozen=True)
class ActConfig:                       # SelfDreamer's action-transition dual prototypes (Eqs. 3-6)
    num_prototypes: int = 16           # k (the paper does not give it; see cloud/losses/README.md)
    scale_action: float = 1.0          # weight of -J_A (its sums taken as means)
    scale_transition: float = 1.0      # weight of -J_T (its sums taken as means)
    lr: float = 0.0                    # Adam lr of both prototype sets; 0 = optim.model_lr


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
    norm: float = 0.0                  # 0 for standard DMC (norm_off), 1 for natural backgrounds
    kl: float = 1.0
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
    proto: ProtoConfig = field(default_factory=ProtoConfig)
    act: ActConfig = field(default_factory=ActConfig)
    kl: KLConfig = field(default_factory=KLConfig)
    tpc: TPCConfig = field(default_factory=TPCConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    loss_scales: LossScales = field(default_factory=LossScales)
    behavior: BehaviorConfig = field(default_factory=BehaviorConfig)
