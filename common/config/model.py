"""Network sizes. The model's nn.Modules take these sections as keyword arguments."""
from dataclasses import dataclass, field


@dataclass(frozen=True)
class EncoderConfig:
    depth: int = 48                    # channels 48, 96, 192, 384
    kernels: tuple[int, ...] = (4, 4, 4, 4)
    act: str = "elu"
    image_size: int = 64               # input side in pixels; must equal env.image_size


@dataclass(frozen=True)
class DecoderConfig:                   # the `dreamer` baseline only
    depth: int = 48
    kernels: tuple[int, ...] = (5, 5, 6, 6)
    act: str = "elu"


@dataclass(frozen=True)
class RSSMConfig:
    deter: int = 200
    hidden: int = 200
    stoch: int = 32
    min_std: float = 0.1
    act: str = "elu"
    # "full": q(s_t | h_t, e_t) as in Dreamer/DreamerPro; "embed": TPC's q(s_t | e_t) with the prior's
    # (stop-gradient) std (reference section 7). Use "embed" exactly when agent.algo == "tpc".
    posterior: str = "full"


@dataclass(frozen=True)
class MLPConfig:
    layers: int = 4
    units: int = 400
    act: str = "elu"


@dataclass(frozen=True)
class ActorConfig:
    layers: int = 4
    units: int = 400
    act: str = "elu"
    min_std: float = 0.1
    init_std: float = 0.0              # added to the pre-softplus std
    mean_scale: float = 5.0            # mean = scale * tanh(mu / scale)
    mode_samples: int = 100            # eval action = the most likely of this many samples


@dataclass(frozen=True)
class ModelConfig:
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    rssm: RSSMConfig = field(default_factory=RSSMConfig)
    reward: MLPConfig = field(default_factory=MLPConfig)
    critic: MLPConfig = field(default_factory=MLPConfig)
    actor: ActorConfig = field(default_factory=ActorConfig)
