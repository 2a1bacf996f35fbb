import pytest

from selfdreamer.common.config import ConfigError, PRESETS, load_config, replace_path, save_config


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_presets_build_and_round_trip_through_yaml(preset, tmp_path):
    cfg = load_config(preset)
    save_config(cfg, tmp_path / "config.yaml")
    assert load_config(file=tmp_path / "config.yaml") == cfg


def test_overrides_are_typed_and_unknown_keys_are_named():
    cfg = load_config("debug", overrides=["train.batch=7", "env.natural_background=true",
                                          "transport.connect=tcp/127.0.0.1:1,tcp/127.0.0.1:2"])
    assert cfg.train.batch == 7 and cfg.env.natural_background is True
    assert cfg.transport.connect == ("tcp/127.0.0.1:1", "tcp/127.0.0.1:2")
    with pytest.raises(ConfigError, match="train.bach"):
        load_config("debug", overrides=["train.bach=3"])
    with pytest.raises(ConfigError, match="train.batch"):
        load_config("debug", overrides=["train.batch=three"])
    with pytest.raises(ConfigError, match="agent.algo"):
        load_config("debug", overrides=["agent.algo=ppo"])


def test_config_is_frozen():
    cfg = load_config("debug")
    with pytest.raises(Exception):
        cfg.train.batch = 3
    assert replace_path(cfg, "train.batch", 3).train.batch == 3 and cfg.train.batch == 2
