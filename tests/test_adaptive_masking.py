"""Content-adaptive masking on the edge (issue 20): the rule and its judge (protocol/masking.py),
the judge on the edge (edge/frame_judge.py), the byte budget's controller (edge/mask_budget.py) on
real dm-control episodes, the envs' render counts, the recorder's checks and the config's."""
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from selfdreamer.benchmarks.rollout import random_episode
from selfdreamer.common.config import ConfigError, load_config
from selfdreamer.edge.dmc_env import MaskedEnv
from selfdreamer.edge.episode import EpisodeMeta, EpisodeRecorder, chunk_bounds
from selfdreamer.edge.frame_judge import FrameJudge
from selfdreamer.edge.frame_masking import Step
from selfdreamer.edge.mask_budget import BudgetController
from selfdreamer.protocol import EpisodeChunk, decode, encode
from selfdreamer.protocol.masking import (JUDGE_SIZE, adaptive_keep, adaptive_problem, area_mean, judge_image,
                                          judge_score, must_keep)


# ---------------------------------------------------------------- the rule (protocol/masking.py)
def test_the_rule_keeps_the_first_step_every_max_gap_and_what_differs_enough():
    assert must_keep(0, -1, 4) and adaptive_keep(0, -1, 0.0, 99.0, 4)
    assert not must_keep(3, 0, 4) and must_keep(4, 0, 4) and must_keep(5, 0, 4)
    assert not adaptive_keep(3, 0, 1.99, 2.0, 4) and adaptive_keep(3, 0, 2.0, 2.0, 4)
    assert all(must_keep(i, i - 1, 1) for i in range(1, 5))          # max gap 1: every frame


def test_the_judge_image_is_the_area_mean_of_the_luma():
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)
    luma = frame.astype(np.float64) @ np.array([0.299, 0.587, 0.114])
    want = luma.reshape(JUDGE_SIZE, 4, JUDGE_SIZE, 4).mean(axis=(1, 3))
    np.testing.assert_allclose(judge_image(frame), want, rtol=1e-5)
    assert judge_image(frame).dtype == np.float32 and judge_image(frame).shape == (16, 16)
    odd = rng.integers(0, 256, (50, 37, 3), dtype=np.uint8)               # bands of unequal sizes
    rows, cols = np.linspace(0, 50, 17).astype(int), np.linspace(0, 37, 17).astype(int)
    brute = [[odd[rows[r]:rows[r + 1], cols[c]:cols[c + 1]].astype(np.float64).mean(axis=(0, 1))
              for c in range(16)] for r in range(16)]
    np.testing.assert_allclose(area_mean(odd, 16), np.array(brute), rtol=1e-5)
    small = rng.integers(0, 256, (16, 16, 3), dtype=np.uint8)            # a low judge render: as it is
    np.testing.assert_allclose(judge_image(small), small.astype(np.float32) @ np.float32([0.299, 0.587, 0.114]))
    assert judge_image(rng.integers(0, 256, (8, 8, 3), dtype=np.uint8)).shape == (8, 8)
    assert judge_score(judge_image(frame), judge_image(frame)) == 0.0
    brighter = np.clip(frame.astype(int) + 10, 0, 255).astype(np.uint8)
    assert judge_score(judge_image(brighter), judge_image(frame)) == pytest.approx(
        np.abs(judge_image(brighter) - judge_image(frame)).mean())


def test_adaptive_problem_names_what_is_wrong():
    assert adaptive_problem([0, 3, 7], 0, 10, 4) == ""
    assert adaptive_problem([5, 6], 5, 2, 1) == ""
    assert "kept_index[0] is 1" in adaptive_problem([1, 3], 0, 4, 4)
    assert "no kept step" in adaptive_problem([], 0, 4, 4)
    assert "to the chunk's end 10" in adaptive_problem([0, 3, 5], 0, 10, 4)


def scripted_frames(n, moves):
    """Frames of constant gray: frame i's gray level is the sum of moves[:i + 1]."""
    level = np.cumsum(moves[:n])
    return [np.full((64, 64, 3), min(255, v), np.uint8) for v in level]


def test_the_judge_keeps_by_content_and_the_max_gap_and_renders_only_what_it_needs():
    moves = [0, 1, 5, 0, 0, 0, 0, 0, 9, 1, 1, 1]       # changes of 5 and 9 gray levels at steps 2 and 8
    frames = scripted_frames(len(moves), moves)
    for mode in ("full", "low"):
        judge = FrameJudge(max_gap=4, threshold=3.0, mode=mode)
        calls = {"full": 0, "low": 0}

        def full(i):
            calls["full"] += 1
            return frames[i]

        def low(i):
            calls["low"] += 1
            return frames[i][::4, ::4]                 # a 16 x 16 image of the same content

        kept = [judge.step(i, 2 * i, lambda i=i: full(i), lambda i=i: low(i))[0] for i in range(len(moves))]
        # 0: first; 2: +5 >= 3; 6: max gap after 2; 8: +9; 1, 3-5, 7, 9-11: below the threshold
        assert [i for i, k in enumerate(kept) if k] == [0, 2, 6, 8], mode
        assert judge.forced == 2 and judge.kept == 4
        if mode == "full":
            assert calls == {"full": 12, "low": 0}
        else:
            assert calls == {"full": 4, "low": 12}    # the full frame for kept steps only
    with pytest.raises(ValueError, match="env.mask_judge"):
        FrameJudge(4, 2.0, "half")


def test_the_controller_moves_the_threshold_by_what_was_spent_so_far():
    from selfdreamer.edge.mask_budget import MARGIN, RESERVE
    ctl = BudgetController(budget=100.0, threshold=2.0, action_dim=2)
    ctl.charge_step()
    ctl.charge_frame(np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8))
    spent, cost = ctl.spent, ctl.cost
    assert cost > 12000 and spent == pytest.approx(512 + 12 + 2 + cost)    # the reset frame: incompressible
    per_step = (1 - MARGIN) * 100.0
    ctl.update(int(spent / per_step) - 10)            # over the allowance: the guard acts, the threshold holds
    assert ctl.threshold == 2.0 and not ctl.affords(int(spent / per_step) - 10)
    ctl.update(int((spent + 0.5 * RESERVE * cost) / per_step))   # within RESERVE frames below it: stricter
    assert ctl.threshold > 2.0
    ctl.update(int((spent + 10 * cost) / per_step))   # far below: more frames are kept
    ctl.update(int((spent + 10 * cost) / per_step))
    assert ctl.threshold < 2.0 and ctl.affords(int((spent + 10 * cost) / per_step))
    ctl.reset()
    assert (ctl.threshold, ctl.spent, ctl.cost) == (2.0, 512, None)
    with pytest.raises(ValueError, match="env.mask_budget"):
        BudgetController(0.0, 2.0, 2)


# ---------------------------------------------------------------- real episodes (dm-control, egl)
def run(task, *over, seed=0, steps=100):
    cfg = load_config("paper", overrides=[f"env.task={task}", f"env.time_limit={2 * steps}", "env.render=fast",
                                          *over])
    with MaskedEnv(cfg.env, seed=seed) as env:
        rec = random_episode(env, np.random.default_rng(seed))
        chunks = rec.chunks(cfg.edge.chunk_steps)
        wire = sum(len(encode(c)) for c in chunks)
        return dict(wire=wire, env_steps=env.env_steps, kept=rec.kept, steps=rec.steps, judge=env.judge,
                    renders=env.renders, judge_renders=env.judge_renders, chunks=chunks)


@pytest.mark.parametrize("seed", [0, 1])
def test_the_controller_meets_its_budget_on_real_episodes(seed):
    p3 = run("cheetah_run", "env.mask_period=3", seed=seed)
    budget = p3["wire"] / p3["env_steps"]               # P=3's bytes per env step on this episode
    a = run("cheetah_run", "env.mask=adaptive", f"env.mask_budget={budget}", seed=seed)
    assert a["env_steps"] == p3["env_steps"]
    assert a["wire"] <= budget * a["env_steps"], (a["wire"] / a["env_steps"], budget)
    judge = a["judge"]
    assert judge.kept == a["kept"] and judge.kept > judge.forced > 0      # content kept some, the max gap others
    assert a["kept"] >= -(-a["steps"] // 4)                                # at least every 4th step
    assert judge.budget.episodes == 1 and judge.budget.over == 0
    assert a["renders"] == a["kept"] and a["judge_renders"] == a["steps"]  # the low judge: DMC's auto
    for c in a["chunks"]:
        assert c.mask == "adaptive" and c.period == 4 and decode(encode(c)) == c


def test_a_budget_below_what_the_max_gap_forces_keeps_only_those_and_says_so():
    a = run("cheetah_run", "env.mask=adaptive", "env.mask_budget=20", "env.mask_judge=full", steps=60)
    judge = a["judge"]
    assert judge.kept == judge.forced == len(range(0, a["steps"], 4))       # steps 0, 4, 8, ...
    assert judge.budget.over == 1 and a["wire"] > 20 * a["env_steps"]
    assert a["renders"] == a["steps"] and a["judge_renders"] == 0            # the full judge renders all


def test_without_a_budget_the_threshold_stays_and_full_observation_keeps_every_frame():
    cfg = load_config("paper", overrides=["env.task=reacher_easy", "env.time_limit=40", "env.render=fast",
                                          "env.mask=adaptive", "env.mask_threshold=255"])
    with MaskedEnv(cfg.env, seed=0) as env:
        assert (env.mask, env.period, env.phase) == ("adaptive", 4, 0)
        rec = random_episode(env, np.random.default_rng(0))
        assert rec.kept == len(range(0, rec.steps, 4)) and env.judge.threshold == 255.0   # only forced
        env.full_observation()
        rec = random_episode(env, np.random.default_rng(0))
        assert env.mask == "period" and rec.kept == rec.steps


def test_the_low_judge_sees_the_natural_background_too():
    a = run("cheetah_run", "env.mask=adaptive", "env.natural_background=true", "env.mask_threshold=20", steps=30)
    b = run("cheetah_run", "env.mask=adaptive", "env.natural_background=true", steps=30)
    assert a["judge_renders"] == a["steps"] == b["judge_renders"]
    assert a["kept"] == len(range(0, a["steps"], 4)) < b["kept"]          # the moving video: changes kept


def test_a_gymnasium_env_judges_on_the_full_frame():
    from selfdreamer.edge.env_factory import wrap_env
    from tests.tiny_env import TinyEnv
    cfg = load_config("debug", overrides=["env.task=tests.tiny_env:make", "env.action_repeat=1", "env.mask=adaptive",
                                          "env.mask_threshold=3", "env.mask_max_gap=5"])
    with wrap_env(TinyEnv(render_mode="rgb_array"), cfg.env, seed=0) as env:
        assert env.judge.mode == "full"
        rec = random_episode(env, np.random.default_rng(0))
        assert env.renders == rec.steps and 0 < rec.kept < rec.steps
        for c in rec.chunks(8):
            assert decode(encode(c)) == c
    bad = load_config("debug", overrides=["env.task=tests.tiny_env:make", "env.mask=adaptive"]).env
    with pytest.raises(ValueError, match="env.mask_judge: 'low'"):
        wrap_env(TinyEnv(render_mode="rgb_array"), type(bad)(**{**bad.__dict__, "mask_judge": "low"}), seed=0)


# ---------------------------------------------------------------- the recorder
def step(i, kept, last):
    frame = np.full((4, 4, 3), i, np.uint8) if kept else None
    return Step(index=i, obs=frame if kept else last, kept=kept, frame=frame, action=np.zeros(2, np.float32),
                reward=float(i), discount=1.0, is_first=i == 0, is_last=False), (frame if kept else last)


def test_the_recorder_checks_the_adaptive_rule_and_cuts_chunks_on_kept_steps():
    meta = EpisodeMeta("run", "e1", "cheetah_run", 3, mask="adaptive")
    rec = EpisodeRecorder(meta, 2, (4, 4, 3))
    with pytest.raises(ValueError, match="the adaptive rule keeps it"):
        rec.add(step(0, False, None)[0], -1)
    pattern = [1, 0, 1, 1, 0, 0, 1, 0, 0, 1, 0]
    last = None
    for i, k in enumerate(pattern):
        s, last = step(i, bool(k), last)
        if i == len(pattern) - 1:
            s = Step(**{**s.__dict__, "is_last": True})
        rec.add(s, -1)
    chunks = rec.chunks(4)
    assert [(c.first_step, len(c.rewards)) for c in chunks] == [(0, 6), (6, 5)]       # 4 -> next kept 6
    assert [c.kept_index.tolist() for c in chunks] == [[0, 2, 3], [6, 9]]
    assert all(c.mask == "adaptive" and c.period == 3 for c in chunks)
    assert [decode(encode(c), expect=EpisodeChunk) for c in chunks] == chunks
    rec = EpisodeRecorder(meta, 2, (4, 4, 3))
    last = None
    for i, k in enumerate([1, 0, 0]):
        s, last = step(i, bool(k), last)
        rec.add(s, -1)
    with pytest.raises(ValueError, match="max gap 3, last kept step 0"):
        rec.add(step(3, False, last)[0], -1)
    assert chunk_bounds(11, 4, 3, kept=np.array([0, 2, 3, 6, 9])) == [(0, 6), (6, 11)]
    assert chunk_bounds(11, 4, 3, kept=np.array([0, 1, 2, 3])) == [(0, 11)]


# ---------------------------------------------------------------- the config
@pytest.mark.parametrize("sets,error", [
    (["env.mask=random"], "env.mask: 'random' is not a choice (allowed: period, adaptive)"),
    (["env.mask=adaptive", "env.mask_max_gap=0"], "env.mask_max_gap: must be in [1, 1000], got 0"),
    (["env.mask=adaptive", "env.mask_budget=0"], "env.mask_budget: must be > 0 bytes per env step"),
    (["env.mask=adaptive", "env.mask_budget=-5"], "env.mask_budget: must be > 0 bytes per env step"),
    (["env.mask=adaptive", "env.mask_budget=lots"], "env.mask_budget: 'lots' is not a number"),
    (["env.mask_budget=300"], "env.mask_budget: '300' with env.mask 'period'"),
    (["env.mask=adaptive", "env.mask_threshold=0"], "env.mask_threshold: must be in (0, 255]"),
    (["env.mask=adaptive", "env.mask_judge=tiny"], "env.mask_judge: 'tiny' is not a choice"),
    (["env.mask=adaptive", "env.mask_judge=low", "env.task=gym:Pendulum-v1"], "env.mask_judge: 'low' with env.task"),
])
def test_bad_adaptive_settings_are_refused_naming_the_key(sets, error):
    with pytest.raises(ConfigError) as info:
        load_config("debug", overrides=sets)
    assert error in str(info.value)


def test_the_adaptive_defaults():
    cfg = load_config("debug")
    assert (cfg.env.mask, cfg.env.mask_max_gap, cfg.env.mask_threshold, cfg.env.mask_budget,
            cfg.env.mask_judge) == ("period", 4, 2.0, "off", "auto")
    ok = load_config("debug", overrides=["env.mask=adaptive", "env.mask_budget=250.5"])
    assert ok.env.mask_budget == "250.5"
