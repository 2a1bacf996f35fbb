"""Network sizes. The model's nn.Modules take these sections as keyword arguments."""
from dataclasses import dataclass, field


@dataclass(frozen=True)
class EncoderConfig:
    depth: int = 48                    # channels 48, 96, 192, 384
    kernels: tuple[int, ...] = (4, 4, 4, 4)
    act: str = "elu"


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


@dataclass(frozen=True)
class ModelConfig:
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    rssm: RSSMConfig = field(default_factory=RSSMConfig)
    reward: MLPConfig = field(default_factory=MLPConfig)
    critic: MLPConfig = field(default_factory=MLPConfig)
    actor: ActorConfig = field(default_factory=ActorConfig)
