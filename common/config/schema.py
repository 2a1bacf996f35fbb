"""The root of the configuration tree."""
from dataclasses import dataclass, field

from .agent import AgentConfig, BehaviorConfig
from .env import EnvConfig
from .model import ModelConfig
from .net import CloudConfig, EdgeConfig, TransportConfig
from .train import TrainConfig


@dataclass(frozen=True)
class Config:
    preset: str = "paper"
    env: EnvConfig = field(default_factory=EnvConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    agent: AgentConfig = field(default_factory=AgentConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    transport: TransportConfig = field(default_factory=TransportConfig)
    edge: EdgeConfig = field(default_factory=EdgeConfig)
    cloud: CloudConfig = field(default_factory=CloudConfig)


__all__ = ["AgentConfig", "BehaviorConfig", "CloudConfig", "Config", "EdgeConfig",
           "EnvConfig", "ModelConfig", "TrainConfig", "TransportConfig"]
