"""The frame-masked edge environment: task names, masking, rendering, action mapping, backgrounds."""
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import cv2
import numpy as np
import pytest
from dm_control import suite

from selfdreamer.common.config import load_config
from selfdreamer.edge.background import (ProceduralBackground, background_mask, composite,
                                         make_background, read_video)
from selfdreamer.edge.dmc_env import MaskedEnv
from selfdreamer.edge.dmc_tasks import default_camera, resolve_task


def env_cfg(**kw):
    overrides = [f"env.{k}={v}" for k, v in {"time_limit": 20, **kw}.items()]
    return load_config("debug", overrides=overrides).env


def run_episode(env, rng, actions=None):
    steps = [env.reset()]
    while not steps[-1].is_last:
        a = rng.uniform(-1, 1, env.action_dim) if actions is None else actions[len(steps) - 1]
        steps.append(env.step(a))
    return steps


# ---------------------------------------------------------------- task names

def test_task_names_and_aliases():
    assert resolve_task("cup_catch") == resolve_task("ball_in_cup_catch")
    assert resolve_task("cup_catch").domain == "ball_in_cup"
    assert (resolve_task("cartpole_swingup_sparse").domain, resolve_task("cartpole_swingup_sparse").task) == \
        ("cartpole", "swingup_sparse")
    assert resolve_task("point_mass_easy").domain == "point_mass"
    assert default_camera("quadruped") == 2 and default_camera("walker") == 0
    with pytest.raises(ValueError, match="cheetah_run"):
        resolve_task("cheetah_rn")


# ---------------------------------------------------------------- masking

@pytest.mark.parametrize("period", [1, 2, 3])
def test_only_kept_steps_are_rendered_and_obs_is_padded(period):
    with MaskedEnv(env_cfg(task="cheetah_run", mask_period=period), seed=0) as env:
        steps = run_episode(env, np.random.default_rng(0))
        assert len(steps) == env.max_steps + 1 == 11
        kept = [s.index for s in steps if s.kept]
        assert kept == [i for i in range(11) if i % period == 0], kept
        assert env.renders == len(kept), (env.renders, kept)
        last = None
        for s in steps:
            assert s.is_first == (s.index == 0) and s.is_last == (s.index == 10)
            assert s.obs.shape == (64, 64, 3) and s.obs.dtype == np.uint8
            if s.kept:
                assert s.frame is s.obs
                last = s.frame
            else:
                assert s.frame is None and s.obs is last
        assert not steps[0].obs.flags.writeable
        assert np.all(steps[0].action == 0) and steps[0].reward == 0.0


def test_the_env_refuses_a_nonzero_mask_phase():
    # the masking rule itself is tested in test_masking.py
    with pytest.raises(ValueError, match="mask_phase"):
        MaskedEnv(env_cfg(mask_period=2, mask_phase=1), seed=0)


def test_time_limit_rounds_up_to_whole_policy_steps():
    with MaskedEnv(env_cfg(time_limit=21, mask_period=1), seed=0) as env:
        steps = run_episode(env, np.random.default_rng(0))
        assert len(steps) == 12 and env.env_steps == 22


# ---------------------------------------------------------------- rendering

def test_default_renderer_equals_physics_render():
    with MaskedEnv(env_cfg(task="walker_run", mask_period=1), seed=3) as env:
        rng = np.random.default_rng(0)
        s = env.reset()
        for _ in range(4):
            expected = env.physics.render(64, 64, camera_id=env.camera)
            assert np.array_equal(s.frame, expected)
            s = env.step(rng.uniform(-1, 1, env.action_dim))


def test_quadruped_uses_camera_2_and_explicit_camera_wins():
    with MaskedEnv(env_cfg(task="quadruped_walk"), seed=0) as env:
        assert env.camera == 2
        assert np.array_equal(env.reset().frame, env.physics.render(64, 64, camera_id=2))
    with MaskedEnv(env_cfg(task="cheetah_run", camera=1), seed=0) as env:
        assert env.camera == 1
        assert np.array_equal(env.reset().frame, env.physics.render(64, 64, camera_id=1))


def test_fast_mode_drops_shadows_but_stays_close():
    with MaskedEnv(env_cfg(task="cheetah_run"), seed=0) as faithful, \
            MaskedEnv(env_cfg(task="cheetah_run", render="fast"), seed=0) as fast:
        a, b = faithful.reset().frame.astype(int), fast.reset().frame.astype(int)
        diff = np.abs(a - b).mean()
        assert 0 < diff < 10, diff   # cheetah's shadows are visible; the rest is the same scene


# ---------------------------------------------------------------- actions, rewards, seeds

def test_rewards_are_summed_over_the_action_repeat():
    rng = np.random.default_rng(1)
    actions = rng.uniform(-1, 1, (10, 6))
    with MaskedEnv(env_cfg(task="cheetah_run", mask_period=2), seed=5) as env:
        steps = run_episode(env, rng, actions)
    ref = suite.load("cheetah", "run", task_kwargs={"random": 5})
    ref.reset()
    for i, a in enumerate(actions):
        a32 = a.astype(np.float32)   # what the env acts with (mapping [-1, 1] onto itself rounds by an ulp)
        expected = sum(ref.step(a32).reward for _ in range(2))
        assert steps[i + 1].reward == pytest.approx(expected, rel=1e-6, abs=1e-9), i
        assert steps[i + 1].discount == 1.0 and np.array_equal(steps[i + 1].action, a.astype(np.float32))


def test_actions_map_linearly_to_the_task_range():
    with MaskedEnv(env_cfg(task="quadruped_walk"), seed=0) as env:
        spec = env._env.action_spec()
        env.reset()
        for a in (np.ones(env.action_dim), -np.ones(env.action_dim), np.zeros(env.action_dim)):
            env.step(a)
            expected = spec.minimum + (a + 1) / 2 * (spec.maximum - spec.minimum)
            assert np.allclose(env.physics.data.ctrl, expected), (env.physics.data.ctrl, expected)
        assert not np.allclose(spec.maximum, 1)   # the range really differs from [-1, 1]


def test_bad_actions_and_call_order_raise():
    with MaskedEnv(env_cfg(task="cheetah_run", time_limit=4), seed=0) as env:
        with pytest.raises(RuntimeError, match="reset"):
            env.step(np.zeros(env.action_dim))
        env.reset()
        with pytest.raises(ValueError, match="shape"):
            env.step(np.zeros(env.action_dim + 1))
        with pytest.raises(ValueError, match="finite"):
            env.step(np.full(env.action_dim, np.nan))
        with pytest.raises(ValueError, match=r"\[-1, 1\]"):
            env.step(np.full(env.action_dim, 1.5))
        env.step(np.zeros(env.action_dim))
        assert env.step(np.ones(env.action_dim)).is_last
        with pytest.raises(RuntimeError, match="reset"):
            env.step(np.zeros(env.action_dim))


def test_seeded_episodes_repeat_and_seeds_differ():
    actions = np.random.default_rng(0).uniform(-1, 1, (10, 1))
    runs = []
    for seed in (7, 7, 8):
        with MaskedEnv(env_cfg(task="cartpole_swingup_sparse", natural_background=True), seed=seed) as env:
            runs.append(run_episode(env, None, actions))
    same = all(np.array_equal(a.obs, b.obs) and a.reward == b.reward for a, b in zip(runs[0], runs[1]))
    assert same
    assert not np.array_equal(runs[0][0].obs, runs[2][0].obs)


# ---------------------------------------------------------------- natural backgrounds

def test_mask_rule_on_a_synthetic_frame():
    frame = np.array([[[10, 20, 30], [30, 20, 10], [10, 30, 20], [20, 20, 20]],
                      [[0, 0, 1], [5, 5, 5], [0, 9, 9], [9, 0, 9]]], np.uint8)
    assert background_mask(frame).tolist() == [[True, False, False, False], [True, False, False, False]]
    bg = np.full_like(frame, 200)
    out = composite(frame, bg)
    assert out[0, 0].tolist() == [200] * 3 and out[1, 0].tolist() == [200] * 3
    assert np.array_equal(out[:, 1:], frame[:, 1:]) and frame[0, 0].tolist() == [10, 20, 30]


COLORS = [(40 * j % 256, 255 - 30 * j, 60 + 20 * j) for j in range(8)]   # RGB, one per video frame


def write_video(path, colors, size=32):
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (size, size))
    assert writer.isOpened()
    for rgb in colors:
        writer.write(np.full((size, size, 3), rgb[::-1], np.uint8))   # OpenCV writes BGR
    writer.release()


def test_video_frames_come_from_the_file_and_advance_on_masked_steps(tmp_path):
    write_video(tmp_path / "clip.avi", COLORS)
    frames = read_video(str(tmp_path / "clip.avi"), 64, 1000)
    assert frames.shape == (8, 64, 64, 3)
    assert np.abs(frames.mean(axis=(1, 2)) - np.array(COLORS)).max() < 8

    cfg = env_cfg(task="walker_run", mask_period=3, natural_background=True, background_dir=str(tmp_path),
                  background_test_fraction=0)          # one video: training reads it (no held-out split)
    with MaskedEnv(cfg, seed=0) as env:
        rng = np.random.default_rng(0)
        s, checked = env.reset(), 0
        start = env.background._start
        while True:
            if s.kept:
                # the video's clock is the step index: it moved on during the masked steps too
                color = np.array(COLORS[(start + s.index) % len(COLORS)])
                video = env.background.frame(s.index)
                assert np.abs(video.reshape(-1, 3).mean(0) - color).max() < 8, (s.index, video[0, 0], color)
                raw = env.physics.render(64, 64, camera_id=0)
                mask = background_mask(raw)
                assert mask.mean() > 0.2   # walker's sky and floor are blue: much of the frame is video
                assert np.array_equal(s.frame[mask], video[mask]) and np.array_equal(s.frame[~mask], raw[~mask])
                checked += 1
            if s.is_last:
                break
            s = env.step(rng.uniform(-1, 1, env.action_dim))
        assert checked == 4 and env.renders == 4   # steps 0, 3, 6, 9 of 0..10


def test_eval_reads_its_own_folder(tmp_path):
    (tmp_path / "train").mkdir()
    (tmp_path / "test").mkdir()
    write_video(tmp_path / "train" / "a.avi", COLORS[:4])
    write_video(tmp_path / "test" / "b.avi", COLORS[4:])
    cfg = env_cfg(natural_background=True, background_dir=str(tmp_path / "train"),
                  eval_background_dir=str(tmp_path / "test"))
    with MaskedEnv(cfg, seed=0) as train, MaskedEnv(cfg, seed=0, eval=True) as ev:
        train.reset(), ev.reset()
        assert train.background.video.endswith("a.avi") and ev.background.video.endswith("b.avi")
    with pytest.raises(ValueError, match="background_dir"):
        make_background(str(tmp_path / "missing"), 64, 0, False)


def test_procedural_background_is_seeded_and_moves():
    a, b, c = (make_background("", 64, s, False) for s in (0, 0, 1))
    ev = make_background("", 64, 0, True)
    assert isinstance(a, ProceduralBackground)
    assert np.array_equal(a.frame(5), b.frame(5))
    assert not np.array_equal(a.frame(5), c.frame(5)) and not np.array_equal(a.frame(5), ev.frame(5))
    moved = np.abs(a.frame(0).astype(int) - a.frame(1)).mean()
    assert moved > 0.5, moved
    assert a.frame(0).std() > 10          # structure, not a flat colour
    first = a.frame(3)
    a.reset()
    assert not np.array_equal(first, a.frame(3))   # a new episode draws a new background
