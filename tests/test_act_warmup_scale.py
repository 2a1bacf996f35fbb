"""ACT's warm-up (the pairs out of a sequence's first step are dropped, as DreamerPro drops that
step from swav and temp) and agent.act.scale (one weight on -J_A and -J_T)."""
import subprocess
import sys

import numpy as np
import pytest
import torch

from selfdreamer.cloud.learn import Learner
from selfdreamer.cloud.learn.losses.act import DualPrototypes, act_losses, transition_pairs
from selfdreamer.common.config import ConfigError, load_config

from test_losses_act import _batch as act_batch

TERMS = ("act_action", "act_transition", "act_pull", "act_t_proto", "act_t_model")


def _data(seed=0, B=3, T=6, n=2, m=5):
    rng = np.random.default_rng(seed)
    action = torch.tensor(rng.uniform(-1, 1, (B, T, n)).astype(np.float32))
    deter = torch.tensor(rng.normal(size=(B, T, m)).astype(np.float32))
    is_first = torch.zeros(B, T, dtype=torch.bool)
    is_first[:, 0] = True
    is_first[1, 4] = True                      # an episode start mid-sequence stays a masked boundary
    return action, deter, is_first


def _perturb_first_step(action, deter):
    """New inputs at step 0 (its h, from the zero initial state) and at step 1's action (which,
    with h_1 - h_0, makes the pair out of step 0)."""
    a, d = action.clone(), deter.clone()
    a[:, :2] = -a[:, :2] + 0.3
    d[:, 0] = d[:, 0] * 5.0 + 2.0
    return a, d


def test_the_first_step_does_not_change_j_a_or_j_t():
    action, deter, is_first = _data()
    k, n, m = 4, action.shape[-1], deter.shape[-1]
    torch.manual_seed(0)
    cA, cT = torch.randn(k, n), torch.randn(k, m)
    a2, d2 = _perturb_first_step(action, deter)
    kept = act_losses(cA, cT, *transition_pairs(action, deter, is_first, warm_up=1))
    moved = act_losses(cA, cT, *transition_pairs(a2, d2, is_first, warm_up=1))
    for key in TERMS:
        assert kept[key].item() == moved[key].item(), key
    # without the warm-up the same perturbation does change them: the test above can fail
    assert act_losses(cA, cT, *transition_pairs(action, deter, is_first))["act_transition"].item() != \
        act_losses(cA, cT, *transition_pairs(a2, d2, is_first))["act_transition"].item()
    # the pairs are i = 1..T-2: B (T - 2), the mid-sequence boundary masked as before
    a, t, mask = transition_pairs(action, deter, is_first, warm_up=1)
    B, T = is_first.shape
    assert a.shape[0] == B * (T - 2) and mask.sum().item() == B * (T - 2) - 1
    torch.testing.assert_close(t[0], deter[0, 2] - deter[0, 1])
    assert a[0].tolist() == action[0, 2].tolist()


def test_dual_prototypes_pass_the_warm_up_through():
    action, deter, is_first = _data(1)
    protos = DualPrototypes(action.shape[-1], deter.shape[-1], 3)
    a2, d2 = _perturb_first_step(action, deter)
    one, two = protos(action, deter, is_first, warm_up=1), protos(a2, d2, is_first, warm_up=1)
    assert all(one[key].item() == two[key].item() for key in TERMS)


def _batch(cfg, A=2, seed=0):
    batch = act_batch(cfg, A, seed)
    return {**batch, "reward": torch.zeros(cfg.train.batch, cfg.train.length)}


def test_the_learner_drops_the_warm_up_pairs():
    """The real update's ACT terms: sum / mean is the learner's pair count, 2B (T - 1 - warm_up)."""
    out = {}
    for reduction in ("mean", "sum"):
        cfg = load_config("debug", overrides=[f"agent.act.reduction={reduction}"])
        out[reduction] = Learner.of(cfg, 2, "cpu", seed=0).update(_batch(cfg))
    B, T = cfg.train.batch, cfg.train.length
    assert out["sum"]["act_t_model"] == pytest.approx(out["mean"]["act_t_model"] * 2 * B * (T - 2), rel=1e-4)


def test_act_scale_weighs_both_terms():
    for scale, want in ((1.0, (1.0, 2.0)), (30.0, (30.0, 60.0)), (0.0, (0.0, 0.0))):
        cfg = load_config("debug", overrides=[f"agent.act.scale={scale}", "agent.act.scale_transition=2"])
        learner = Learner.of(cfg, 2, "cpu", seed=0)
        assert (learner.scales["act_action"], learner.scales["act_transition"]) == want, scale
    assert load_config("debug").agent.act.scale == 1.0


def test_the_scaled_terms_enter_the_model_loss():
    """model_loss = sum of scale_k loss_k: scaling ACT by s moves the model loss by (s - 1) x its terms."""
    got = {}
    for scale in (1.0, 3.0):
        cfg = load_config("debug", overrides=[f"agent.act.scale={scale}"])
        learner = Learner.of(cfg, 2, "cpu", seed=0)
        got[scale] = learner.update(_batch(cfg))
    act = got[1.0]["act_action_loss"] + got[1.0]["act_transition_loss"]
    assert got[3.0]["act_transition_loss"] == pytest.approx(got[1.0]["act_transition_loss"], rel=1e-6)   # same pass
    assert got[3.0]["model_loss"] - got[1.0]["model_loss"] == pytest.approx(2.0 * act, rel=1e-4, abs=1e-5)


@pytest.mark.parametrize("bad", ["-1", "nan", "inf", "-inf"])
def test_a_bad_act_scale_is_refused_naming_the_key(bad):
    with pytest.raises(ConfigError, match=r"agent\.act\.scale: .* is not a weight \(allowed: a finite number >= 0\)"):
        load_config("debug", overrides=[f"agent.act.scale={bad}"])


def test_a_bad_act_scale_stops_selfdreamer_train_with_one_line(tmp_path):
    done = subprocess.run([sys.executable, "-m", "selfdreamer.deploy.single", "--preset", "debug", "--logdir",
                           str(tmp_path / "run"), "--set", "agent.act.scale=-2"], capture_output=True, text=True)
    assert done.returncode == 2, done.stderr
    assert done.stderr.strip() == ("selfdreamer-train: agent.act.scale: -2.0 is not a weight "
                                   "(allowed: a finite number >= 0)"), done.stderr
    assert not (tmp_path / "run").exists()
