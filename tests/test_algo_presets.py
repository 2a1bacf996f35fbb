"""Per-algorithm preset layers: the paper preset's batch is each reference code base's (issue 11)."""
import pytest

from selfdreamer.common.config import ConfigError, load_config, save_config
from selfdreamer.common.config import cli

# DreamerPro/, Dreamer/ and TPC/ dreamerv2/configs.yaml `dataset` (notes sections 3.1, 6, 7)
REFERENCE = {"selfdreamer": (50, 51), "dreamerpro": (50, 51), "dreamer": (50, 50), "tpc": (150, 50)}


@pytest.mark.parametrize("algo", sorted(REFERENCE))
def test_paper_preset_batch_is_the_references(algo):
    t = load_config("paper", values={"agent.algo": algo}).train
    assert (t.batch, t.length) == REFERENCE[algo]


def test_the_algo_is_found_wherever_it_is_given(tmp_path):
    assert load_config("paper", overrides=["agent.algo=tpc"]).train.batch == 150
    (tmp_path / "c.yaml").write_text("agent:\n  algo: tpc\n")
    assert load_config("paper", file=tmp_path / "c.yaml").train.batch == 150
    args = cli.parser("x", "x")
    cli.add_config_args(args, algo=True)
    cfg = cli.config_from_args(args.parse_args(["--preset", "paper", "--algo", "tpc"]))
    assert (cfg.train.batch, cfg.train.length, cfg.model.rssm.posterior) == (150, 50, "embed")


def test_an_explicit_batch_wins_over_the_algo_layer(tmp_path):
    t = load_config("paper", values={"agent.algo": "tpc"}, overrides=["train.batch=20"]).train
    assert (t.batch, t.length) == (20, 50)
    (tmp_path / "c.yaml").write_text("agent:\n  algo: tpc\ntrain:\n  length: 64\n")
    t = load_config("paper", file=tmp_path / "c.yaml").train
    assert (t.batch, t.length) == (150, 64)


def test_the_other_presets_keep_one_batch_for_every_algo():
    for preset, want in (("small", (16, 32)), ("debug", (2, 8))):
        for algo in REFERENCE:
            t = load_config(preset, values={"agent.algo": algo}).train
            assert (t.batch, t.length) == want, (preset, algo)


def test_a_saved_config_reloads_to_itself(tmp_path):
    """What a resumed run reads: the saved file holds every value, so the layer changes nothing;
    a saved tpc run with another batch keeps it."""
    cfg = load_config("paper", values={"agent.algo": "tpc"}, overrides=["train.batch=64"])
    save_config(cfg, tmp_path / "config.yaml")
    assert load_config(file=tmp_path / "config.yaml") == cfg


def test_mask_aware_and_act_reduction_are_checked():
    cfg = load_config("debug", overrides=["agent.mask_aware=true", "agent.act.reduction=sum"])
    assert cfg.agent.mask_aware is True and cfg.agent.act.reduction == "sum"
    assert load_config("debug").agent.act.reduction == "mean" and not load_config("debug").agent.mask_aware
    with pytest.raises(ConfigError, match=r"agent\.act\.reduction: 'avg' is not a choice \(allowed: mean, sum\)"):
        load_config("debug", overrides=["agent.act.reduction=avg"])
    with pytest.raises(ConfigError, match=r"agent\.mask_aware: true with agent\.algo 'tpc'"):
        load_config("debug", overrides=["agent.mask_aware=true", "agent.algo=tpc"])
