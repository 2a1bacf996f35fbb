"""Natural backgrounds evaluate on held-out backgrounds by default (issue 21, part 1): a video folder
is split into training and evaluation videos, the procedural background evaluates on seeds of its
own; and a training episode is a function of its seed alone (MaskedEnv.seed_episode)."""
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest

from selfdreamer.common.config import load_config
from selfdreamer.edge.background import ProceduralBackground, background_files, split_videos
from selfdreamer.edge.dmc_env import MaskedEnv


def env_cfg(**kw):
    return load_config("debug", overrides=[f"env.{k}={v}" for k, v in
                                           {"time_limit": 20, "natural_background": True, **kw}.items()]).env


def write_videos(folder, names):
    folder.mkdir(exist_ok=True)
    for i, name in enumerate(names):
        writer = cv2.VideoWriter(str(folder / name), cv2.VideoWriter_fourcc(*"MJPG"), 10, (16, 16))
        for k in range(3):
            writer.write(np.full((16, 16, 3), (20 * i + 5 * k) % 256, np.uint8))
        writer.release()


def test_split_videos_holds_out_an_even_spread_deterministically():
    files = [f"/v/{c}.mp4" for c in "abcdefghij"]
    train, test = split_videos(files, 0.2)
    assert test == ["/v/c.mp4", "/v/h.mp4"] and len(train) == 8 and not set(train) & set(test)
    assert set(train) | set(test) == set(files)
    assert split_videos(list(reversed(files)), 0.2) == (train, test)      # name order, not listing order
    assert split_videos(files[:3], 0.2)[1] == ["/v/b.mp4"]               # at least one held out
    assert split_videos(files, 0.0) == (files, files)                    # 0: evaluate on the training videos
    with pytest.raises(ValueError, match=r"holds 1 video file\(s\).*env\.background_test_fraction"):
        split_videos(files[:1], 0.2)


def test_envs_train_and_evaluate_on_disjoint_videos(tmp_path):
    names = [f"clip{i}.avi" for i in range(5)]
    write_videos(tmp_path / "all", names)
    cfg = env_cfg(background_dir=str(tmp_path / "all"))
    folder, held = background_files(cfg, eval=True)
    assert [os.path.basename(f) for f in held] == ["clip2.avi"]
    with MaskedEnv(cfg, seed=0) as train, MaskedEnv(cfg, seed=3, eval=True) as ev:
        assert sorted(os.path.basename(f) for f in train.background.files) == ["clip0.avi", "clip1.avi",
                                                                                "clip3.avi", "clip4.avi"]
        seen_train, seen_eval = set(), set()
        for _ in range(6):
            train.reset(), ev.reset()
            seen_train.add(os.path.basename(train.background.video))
            seen_eval.add(os.path.basename(ev.background.video))
        assert seen_eval == {"clip2.avi"} and "clip2.avi" not in seen_train
    # a folder of held-out videos of its own: evaluation reads it, training reads every video of the other
    write_videos(tmp_path / "test", ["other.avi"])
    both = env_cfg(background_dir=str(tmp_path / "all"), eval_background_dir=str(tmp_path / "test"))
    assert len(background_files(both, eval=False)[1]) == 5
    assert [os.path.basename(f) for f in background_files(both, eval=True)[1]] == ["other.avi"]
    assert len(background_files(env_cfg(background_dir=str(tmp_path / "all"), background_test_fraction=0),
                                eval=True)[1]) == 5


def test_the_procedural_background_evaluates_on_seeds_training_never_draws():
    from selfdreamer.edge.background import background_rng
    train, ev = (ProceduralBackground(16, background_rng(s, e), eval=e) for s, e in ((0, False), (0, True)))
    train_seeds, eval_seeds = set(), set()
    for _ in range(50):
        train_seeds.add(train.background_seed)
        eval_seeds.add(ev.background_seed)
        train.reset(), ev.reset()
    assert all(s % 2 == 0 for s in train_seeds) and all(s % 2 == 1 for s in eval_seeds)
    assert len(train_seeds) == 50 and len(eval_seeds) == 50
    with MaskedEnv(env_cfg(), seed=5, eval=True) as env:
        env.reset()
        assert env.background.background_seed % 2 == 1


def test_seed_episode_makes_an_episode_a_function_of_its_seed():
    starts = []
    for construction in (1, 2):
        with MaskedEnv(env_cfg(task="cartpole_swingup", mask_period=1), seed=construction) as env:
            env.reset()                                     # some episode first: the streams move on
            env.step(np.zeros(env.action_dim))
            env.seed_episode(77)
            step = env.reset()
            starts.append((np.array(env.physics.get_state()), step.obs.copy(), env.background.background_seed))
    assert np.array_equal(starts[0][0], starts[1][0]) and np.array_equal(starts[0][1], starts[1][1])
    assert starts[0][2] == starts[1][2]


def test_selfdreamer_train_refuses_a_folder_it_cannot_hold_videos_out_of(tmp_path):
    write_videos(tmp_path / "one", ["only.avi"])
    done = subprocess.run([sys.executable, "-m", "selfdreamer.deploy.single", "--preset", "debug", "--logdir",
                           str(tmp_path / "run"), "--set", "env.natural_background=true",
                           "--set", f"env.background_dir={tmp_path / 'one'}"],
                          capture_output=True, text=True, env=dict(os.environ, MUJOCO_GL="egl"))
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert done.stderr.startswith("selfdreamer-train: env.background_dir:") and "background_test_fraction" in done.stderr
    assert not (tmp_path / "run").exists()
