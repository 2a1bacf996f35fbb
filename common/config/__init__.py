"""Configuration: parsed once at the entry point, frozen, saved to the run folder, handed out by section.

    cfg = load_config(preset="small", file="my.yaml", overrides=["train.batch=8"])
    RSSM(**asdict(cfg.model.rssm))          # sections are frozen dataclasses

Nothing mutates a Config after it is built; `replace_path(cfg, "a.b", v)` returns a new one.
"""
from .schema import (
    AgentConfig,
    BehaviorConfig,
    CloudConfig,
    Config,
    EdgeConfig,
    EnvConfig,
    ModelConfig,
    TrainConfig,
    TransportConfig,
)
from .errors import ConfigError
from .load import config_from_dict, config_to_dict, load_config, replace_path, save_config
from .presets import DEFAULT_PRESET, PRESETS
from .validate import check_device, validate

__all__ = [
    "AgentConfig", "BehaviorConfig", "CloudConfig", "Config", "ConfigError", "EdgeConfig", "EnvConfig",
    "ModelConfig", "TrainConfig", "TransportConfig", "DEFAULT_PRESET", "PRESETS", "check_device", "validate",
    "config_from_dict", "config_to_dict", "load_config", "replace_path", "save_config",
]
