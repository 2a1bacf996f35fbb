"""Gymnasium environments at the edge: task names and their wire form, the GymEnv adapter on a
tiny numpy env (masking, resizing, action rescaling, episode ends, seeds), the errors, and a real
gym:InvertedPendulum-v5 under MUJOCO_GL=egl."""
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from selfdreamer.cloud.ingest import Rules, check_chunk
from selfdreamer.common.config import ConfigError, load_config
from selfdreamer.common.config.tasks import (DMC_TASKS, canonical_task, check_task, task_from_wire, task_kind,
                                             wire_task)
from selfdreamer.edge.env_factory import make_env, wrap_env
from selfdreamer.edge.episode import EpisodeMeta, EpisodeRecorder
from selfdreamer.protocol import keys

from tiny_env import TinyEnv


def env_cfg(task="tests.tiny_env:make", **kw):
    return load_config("debug", values={"env.task": task, "env.time_limit": 100, **{f"env.{k}": v for k, v in kw.items()}}).env


def run(env, rng=None, actions=None):
    rng = rng or np.random.default_rng(0)
    steps = [env.reset()]
    while not steps[-1].is_last:
        a = rng.uniform(-1, 1, env.action_dim) if actions is None else actions[len(steps) - 1]
        steps.append(env.step(a))
    return steps


# ---------------------------------------------------------------- names

def test_dmc_task_list_equals_the_installed_dm_control():
    from dm_control import suite
    assert set(DMC_TASKS) == {f"{d}_{t}" for d, t in suite.ALL_TASKS}


GOOD = ["cheetah_run", "cup_catch", "gym:InvertedPendulum-v5", "gym:HalfCheetah-v5", "gym:ALE/Pong-v5",
        "gym:CartPole-v1", "tests.tiny_env:make", "mymod:make_env", "a.b.c:_f", "gym_robots.arm:make"]


@pytest.mark.parametrize("name", GOOD)
def test_task_names_accepted_and_their_wire_form_is_an_id_that_maps_back(name):
    assert check_task("env.task", name) == name
    wire = wire_task(name)
    assert keys.check_id("task", wire) == wire
    assert task_from_wire(wire) == canonical_task(name)
    assert canonical_task(wire) == wire                     # the cloud's check leaves it alone


def test_wire_forms_are_one_to_one():
    names = GOOD + ["gym:ALE-Pong-v5", "ALE.Pong:v5", "ALE:Pong", "gym:a/b", "a:b", "gym:a_b"]
    names = [n for n in names if n not in ("cup_catch",)]          # an alias of ball_in_cup_catch
    for n in names:
        check_task("env.task", n)
    assert len({wire_task(n) for n in names}) == len(names)
    assert wire_task("gym:InvertedPendulum-v5") == "gym.InvertedPendulum-v5"
    assert wire_task("gym:ALE/Pong-v5") == "gym.ALE.Pong-v5"
    assert wire_task("tests.tiny_env:make") == "tests.tiny_env.make"
    assert [task_kind(n) for n in ("cheetah_run", "gym:X-v0", "m:f")] == ["dmc", "gym", "factory"]


@pytest.mark.parametrize("name,message", [
    ("gym:", "is not a Gymnasium task"), ("gym:a.b-v0", "is not a Gymnasium task"),
    ("gym:x:y", "is not a Gymnasium task"), ("gym:a/b/c", "is not a Gymnasium task"),
    ("_private:make", "is not a factory task"), ("my mod:make", "is not a factory task"),
    ("mod:make.sub", "is not a factory task"), ("gym.envs:make", "module named gym"),
    ("cheetah_rn", "did you mean cheetah_run"), ("gym:" + "A" * 130, "too long"),
])
def test_bad_task_names_are_refused_at_config_load(name, message):
    with pytest.raises(ConfigError, match=message):
        load_config("debug", values={"env.task": name})


def test_the_cloud_rules_compare_wire_forms_and_periods():
    cfg = load_config("debug", values={"env.task": "gym:InvertedPendulum-v5", "cloud.accept_periods": "1,3"})
    assert cfg.cloud.accept_periods == (1, 3)
    rules = Rules.of(cfg, "r")
    assert rules.task == "gym.InvertedPendulum-v5" and rules.periods == (1, 3)
    from test_transport_cloud import make_chunk
    gym_task = "gym.InvertedPendulum-v5"
    assert check_chunk(make_chunk("ep-1", run="r", task=gym_task, period=3), rules, "") == ""
    assert check_chunk(make_chunk("ep-1", run="r", task=gym_task, period=2), rules, "") == \
        "EpisodeChunk.period: P=2, this cloud accepts only P in 1, 3 (cloud.accept_periods)"
    assert "this run trains 'gym.InvertedPendulum-v5'" in check_chunk(make_chunk("ep-1", run="r", period=3), rules, "")
    assert check_chunk(make_chunk("ep-1", run="r", period=2), Rules.of(load_config("debug"), "r"), "") == ""
    with pytest.raises(ConfigError, match=r"cloud.accept_periods\[1\]: must be in \[1, 1000\], got 0"):
        load_config("debug", values={"cloud.accept_periods": [2, 0]})


# ---------------------------------------------------------------- the adapter

@pytest.mark.parametrize("period", [1, 2, 3])
def test_only_kept_steps_are_rendered_resized_and_padded(period):
    with make_env(env_cfg(mask_period=period), seed=0) as env:
        steps = run(env)
        assert env.task == "tests.tiny_env.make" and env.action_dim == 2
        assert len(steps) == 16 and steps[-1].is_last and steps[-1].discount == 1.0   # truncated: 30 env steps
        kept = [s.index for s in steps if s.kept]
        assert kept == list(range(0, 16, period)) and env.renders == len(kept)
        last = None
        for s in steps:
            assert s.obs.shape == (64, 64, 3) and s.obs.dtype == np.uint8 and not s.obs.flags.writeable
            if s.kept:
                last = s.frame
                assert s.obs is s.frame
            else:
                assert s.frame is None and s.obs is last
        assert np.all(steps[0].action == 0) and steps[0].reward == 0.0 and steps[0].is_first


def test_frames_are_resized_with_inter_area_or_asked_for_at_the_right_size():
    import cv2
    raw = TinyEnv(render_mode="rgb_array")
    with wrap_env(raw, env_cfg(), seed=3) as env:
        first = env.reset().frame
        assert np.array_equal(first, cv2.resize(raw.render(), (64, 64), interpolation=cv2.INTER_AREA))
    with make_env(env_cfg("tests.tiny_env:make_sized"), seed=3) as env:
        assert env.unwrapped.size == 64                       # the factory was given width=height=64
        assert env.reset().frame.shape == (64, 64, 3)


def test_actions_are_rescaled_onto_the_box_and_rewards_summed_over_the_repeat():
    raw = TinyEnv(render_mode="rgb_array")                   # Box [-2, 2]^2
    with wrap_env(raw, env_cfg(action_repeat=2), seed=0) as env:
        env.reset()
        step = env.step(np.array([1.0, -0.5], np.float32))
        assert np.allclose(raw.actions, [[2.0, -1.0], [2.0, -1.0]])
        assert raw.actions[0].dtype == np.float64 and len(raw.actions) == 2 and env.env_steps == 2
        assert np.allclose(step.action, [1.0, -0.5])            # the wire keeps the actor's values
        with pytest.raises(ValueError, match="outside"):
            env.step(np.array([1.5, 0.0]))


def test_terminated_has_discount_0_truncated_1_and_the_time_limit_applies_on_top():
    raw = TinyEnv(render_mode="rgb_array", terminate_at=7)
    with wrap_env(raw, env_cfg(action_repeat=2), seed=0) as env:
        steps = run(env)
        assert len(steps) == 5 and steps[-1].is_terminal and steps[-1].discount == 0.0   # env steps 8 > 7
    raw = TinyEnv(render_mode="rgb_array", horizon=5)
    with wrap_env(raw, env_cfg(action_repeat=2), seed=0) as env:
        steps = run(env)
        assert len(steps) == 4 and steps[-1].is_last and steps[-1].discount == 1.0       # truncated at 5
    raw = TinyEnv(render_mode="rgb_array")
    with wrap_env(raw, env_cfg(action_repeat=2, time_limit=10), seed=0) as env:
        steps = run(env)
        assert len(steps) == 6 and steps[-1].discount == 1.0 and env.max_steps == 5
        with pytest.raises(RuntimeError, match="reset"):
            env.step(np.zeros(2))


def test_episode_k_is_re_created_from_the_seed_and_k_alone():
    def episodes(env, n):
        return [np.stack([s.obs for s in run(env, np.random.default_rng(k))]) for k in range(n)]
    with make_env(env_cfg(), seed=7) as a, make_env(env_cfg(), seed=7) as b, make_env(env_cfg(), seed=8) as c:
        ea, eb, ec = episodes(a, 3), episodes(b, 3), episodes(c, 1)
    assert all(np.array_equal(x, y) for x, y in zip(ea, eb))
    assert not np.array_equal(ea[0], ea[1]) and not np.array_equal(ea[0], ec[0])


def test_chunks_of_a_gym_episode_carry_the_wire_task(tmp_path):
    with make_env(env_cfg(mask_period=2), seed=0) as env:
        rec = EpisodeRecorder(EpisodeMeta("r", "e", env.task, env.period), env.action_dim, env.image_shape)
        for s in run(env):
            rec.add(s, -1)
    chunks = rec.chunks(8)
    assert {c.task for c in chunks} == {"tests.tiny_env.make"} and sum(len(c.frames) for c in chunks) == 8


# ---------------------------------------------------------------- errors, each one line

@pytest.mark.parametrize("task,message", [
    ("tests.tiny_env:make_discrete", "action space Discrete(3) is not supported"),
    ("tests.tiny_env:make_no_pixels", "renders no pixels (render_mode None)"),
    ("tests.tiny_env:make_broken", "the factory raised RuntimeError: the robot is not plugged in (second line"),
    ("tests.tiny_env:nothing", "module tests.tiny_env has no 'nothing'"),
    ("tests.tiny_env:DEFAULT_SIZE", "has a non-callable 'DEFAULT_SIZE'"),
    ("no_such_module.sub:make", "cannot import no_such_module.sub (ModuleNotFoundError"),
    ("gym:NoSuchEnvAtAll-v0", "is not a registered Gymnasium env"),
    ("gym:CartPole-v1", "action space Discrete(2) is not supported"),
])
def test_env_errors_are_one_line_and_name_the_setting(task, message):
    with pytest.raises(ValueError) as info:
        make_env(env_cfg(task), seed=0)
    text = str(info.value)
    assert message in text and "\n" not in text and text.startswith("env.task: "), text


def test_settings_a_gym_env_cannot_honour_are_refused():
    with pytest.raises(ValueError, match="env.natural_background: only DMC tasks"):
        make_env(env_cfg(natural_background=True), seed=0)
    with pytest.raises(ValueError, match="env.render=fast: tests.tiny_env:make is not a MuJoCo env"):
        make_env(env_cfg(render="fast"), seed=0)
    with pytest.raises(ValueError, match="env.camera: tests.tiny_env:make does not take camera_id"):
        make_env(env_cfg(camera=1), seed=0)
    with pytest.raises(ValueError, match="finite bounds"):
        from gymnasium import spaces
        wrap_env(TinyEnv("rgb_array", action_space=spaces.Box(-np.inf, np.inf, (2,))), env_cfg(), 0)


def test_a_missing_gymnasium_says_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "gymnasium", None)          # import gymnasium -> ImportError
    with pytest.raises(ConfigError, match=r"needs Gymnasium, which is not installed: pip install 'selfdreamer\[gym\]'"):
        make_env(env_cfg("gym:InvertedPendulum-v5"), seed=0)


# ---------------------------------------------------------------- a real MuJoCo env

def test_gym_inverted_pendulum_renders_64x64_with_the_box_rescaled():
    with make_env(env_cfg("gym:InvertedPendulum-v5", mask_period=2, action_repeat=1, time_limit=200), seed=0) as env:
        assert env.task == "gym.InvertedPendulum-v5" and env.action_dim == 1
        assert np.allclose(env._low, -3.0) and np.allclose(env._high, 3.0)
        steps = run(env, actions=np.zeros((200, 1)))            # with no force the pole falls, slowly
        assert steps[0].obs.shape == (64, 64, 3) and steps[0].obs.std() > 0
        assert env.renders == len([s for s in steps if s.kept]) == (len(steps) + 1) // 2
        assert 5 < len(steps) < 201 and steps[-1].is_terminal and steps[-2].reward == 1.0
    with make_env(env_cfg("gym:InvertedPendulum-v5", render="fast"), seed=0) as env:   # no shadows
        assert env.reset().obs.shape == (64, 64, 3)
        assert not env.unwrapped.unwrapped.model.light_castshadow.any()


# ---------------------------------------------------------------- the single-process loop and the benchmark

def test_the_single_process_loop_trains_on_a_gym_task(tmp_path):
    from selfdreamer.deploy import single
    from selfdreamer.cloud.store import ChunkStore
    cfg = load_config("debug", overrides=["env.task=tests.tiny_env:make", "env.mask_period=3", "train.steps=90",
                                          "train.prefill=30", "train.pretrain=1", "train.train_every=5",
                                          "train.eval_every=60", "train.eval_eps=1", "train.threads=1"])
    summary = single.train(cfg, str(tmp_path / "run"), echo=False)
    assert summary["env_step"] == 90 and summary["updates"] >= 2
    chunks = list(ChunkStore(str(tmp_path / "run" / "store")).iter_chunks(include_eval=False))
    assert {(c.task, c.period) for c in chunks} == {("tests.tiny_env.make", 3)}


def test_bandwidth_benchmark_on_a_gym_task_reports_steps_per_second(tmp_path, capsys):
    import json
    from selfdreamer.benchmarks import cli
    out = tmp_path / "bw.json"
    assert cli.main(["bandwidth", "--task", "tests.tiny_env:make", "--periods", "1", "2", "--steps", "20",
                     "--repeats", "1", "--json", str(out)]) == 0
    recs = json.loads(out.read_text())
    assert [(r["task"], r["period"], r["episodes"], r["steps"]) for r in recs] == \
        [("tests.tiny_env:make", 1, 2, 32), ("tests.tiny_env:make", 2, 2, 32)]     # 2 episodes of 16 steps
    assert [r["kept_frames"] for r in recs] == [32, 16] and all(r["steps_per_s"] > 0 for r in recs)
    assert "steps/s" in capsys.readouterr().out
    assert cli.main(["bandwidth", "--task", "gym:NoSuchEnvAtAll-v0", "--periods", "1"]) == 2
