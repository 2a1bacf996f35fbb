"""Episode chunks, bandwidth accounting and the benchmark commands, on short episodes."""
import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from selfdreamer.benchmarks import bandwidth, cli, render_fast
from selfdreamer.common.config import load_config
from selfdreamer.edge.accounting import BandwidthCounters, episode_bytes
from selfdreamer.edge.dmc_env import MaskedEnv
from selfdreamer.edge.episode import EpisodeMeta, EpisodeRecorder, chunk_bounds
from selfdreamer.protocol import EpisodeChunk, decode, encode
from selfdreamer.protocol.masking import is_kept


def record(task="cheetah_run", period=3, time_limit=40, versions=None, seed=0):
    cfg = load_config("debug", overrides=[f"env.task={task}", f"env.mask_period={period}",
                                          f"env.time_limit={time_limit}"]).env
    with MaskedEnv(cfg, seed) as env:
        rec = EpisodeRecorder(EpisodeMeta("run", "edge-1", env.task, period), env.action_dim, env.image_shape)
        rng = np.random.default_rng(seed)
        steps = [env.reset()]
        rec.add(steps[0], policy_version=-1)
        while not steps[-1].is_last:
            steps.append(env.step(rng.uniform(-1, 1, env.action_dim)))
            rec.add(steps[-1], policy_version=versions[len(steps) - 1] if versions else 3)
        return rec, steps


def pad(chunks):
    """The cloud's view: each step's observation is its chunk's last kept frame at or before it."""
    obs = []
    for c in chunks:
        for i in range(c.first_step, c.first_step + len(c.rewards)):
            j = np.searchsorted(c.kept_index, i, side="right") - 1
            assert j >= 0, f"chunk {c.chunk_index} step {i} has no kept frame before it"
            obs.append(c.frames[j])
    return obs


@pytest.mark.parametrize("steps,chunk_steps,period", [(21, 5, 3), (21, 501, 2), (501, 100, 3), (7, 1, 1),
                                                      (10, 4, 4)])
def test_chunk_bounds_cover_the_episode_and_start_on_kept_steps(steps, chunk_steps, period):
    bounds = chunk_bounds(steps, chunk_steps, period)
    assert bounds[0][0] == 0 and bounds[-1][1] == steps
    assert all(a[1] == b[0] for a, b in zip(bounds, bounds[1:]))
    assert all(is_kept(start, period) and stop > start for start, stop in bounds)
    assert all(stop - start < chunk_steps + period for start, stop in bounds[:-1]), bounds
    if chunk_steps >= steps:
        assert bounds == [(0, steps)]


def test_chunk_bounds_example():
    assert chunk_bounds(21, 5, 3) == [(0, 6), (6, 12), (12, 18), (18, 21)]


def test_chunks_decode_and_pad_back_to_what_the_policy_saw():
    rec, steps = record(period=3, time_limit=40)                     # 21 steps, kept 0, 3, ..., 18
    chunks = rec.chunks(chunk_steps=5)
    assert [c.first_step for c in chunks] == [0, 6, 12, 18]
    data = [encode(c) for c in chunks]
    back = [decode(d, EpisodeChunk) for d in data]
    assert {c.episode_id for c in back} == {rec.meta.episode_id} and rec.meta.episode_id.startswith("edge-1-")
    assert [c.chunk_index for c in back] == [0, 1, 2, 3] and all(c.chunk_count == 4 for c in back)
    assert all(c.episode_steps == 21 and c.period == 3 and c.task == "cheetah_run" for c in back)
    padded = pad(back)
    assert len(padded) == len(steps)
    for s, o in zip(steps, padded):
        assert np.array_equal(s.obs, o), s.index
    actions = np.concatenate([c.actions for c in back])
    rewards = np.concatenate([c.rewards for c in back])
    assert np.array_equal(actions, np.stack([s.action for s in steps]))
    assert np.array_equal(rewards, np.array([s.reward for s in steps], np.float32))
    assert np.all(np.concatenate([c.discounts for c in back]) == 1.0)


def test_policy_version_is_the_oldest_that_acted_in_the_chunk():
    versions = [None] + [1] * 7 + [2] * 13                            # swapped weights at step 8
    rec, _ = record(period=2, time_limit=40, versions=versions)
    chunks = rec.chunks(chunk_steps=6)                                # [0,6) [6,12) [12,18) [18,21)
    assert [c.policy_version for c in chunks] == [1, 1, 2, 2]


def test_recorder_rejects_misuse():
    rec, steps = record(period=2, time_limit=8)
    with pytest.raises(RuntimeError, match="already ended"):
        rec.add(steps[-1], 0)
    fresh = EpisodeRecorder(EpisodeMeta("run", "e", "cheetah_run", 2), 6, (64, 64, 3))
    with pytest.raises(ValueError, match="expected step 0"):
        fresh.add(steps[1], 0)
    fresh.add(steps[0], -1)
    with pytest.raises(RuntimeError, match="has not ended"):
        fresh.chunks(10)
    wrong_period = EpisodeRecorder(EpisodeMeta("run", "e", "cheetah_run", 3), 6, (64, 64, 3))
    wrong_period.add(steps[0], -1)
    wrong_period.add(steps[1], 0)                                     # step 1: masked under P=2 and P=3
    with pytest.raises(ValueError, match="disagrees"):
        wrong_period.add(steps[2], 0)                                 # step 2: kept under P=2 only


def test_episode_bytes_count_every_frame_kept_frames_and_every_wire_byte():
    rec, steps = record(period=3, time_limit=40)
    chunks = rec.chunks(chunk_steps=8)
    data = [encode(c) for c in chunks]
    ep = episode_bytes(chunks, data)
    per_step = 6 * 4 + 4                                               # cheetah: 6 float32 actions + reward
    assert (ep.steps, ep.kept) == (21, 7)
    assert ep.raw == 21 * (64 * 64 * 3 + per_step)
    assert ep.masked == 7 * 64 * 64 * 3 + 21 * per_step
    assert ep.wire == sum(len(d) for d in data) and ep.ratio == ep.raw / ep.wire
    totals = BandwidthCounters()
    totals.add(ep)
    totals.add(ep)
    assert totals.counters()["raw_bytes"] == 2 * ep.raw and totals.episodes == 2


def test_bandwidth_benchmark_runs_and_writes_records(tmp_path, capsys):
    out = tmp_path / "bw.json"
    rc = cli.main(["bandwidth", "--tasks", "reacher_easy", "--periods", "1", "3", "--steps", "12",
                   "--repeats", "1", "--json", str(out)])
    assert rc == 0
    records = json.loads(out.read_text())
    assert [(r["task"], r["period"]) for r in records] == [("reacher_easy", 1), ("reacher_easy", 3)]
    for r in records:
        assert r["raw_bytes"] == 13 * (64 * 64 * 3 + 3 * 4)          # reacher: 2 actions + reward
        assert r["ratio"] == pytest.approx(r["raw_bytes"] / r["wire_bytes"])
        assert r["png_ratio"] == pytest.approx(r["raw_bytes"] / r["png_wire_bytes"])
        for key in ("encode_ms_per_kept_frame", "decode_ms_per_kept_frame"):
            assert r[key] > 0
    assert [r["kept_frames"] for r in records] == [13, 5]
    assert records[1]["wire_bytes"] < records[0]["wire_bytes"]
    text = capsys.readouterr().out
    assert "walker_run ratio" in text and "n/a" in text and "png ratio" in text


def test_benchmark_targets_are_judged_from_the_records():
    base = {"encode_ms_per_kept_frame": 0.1, "vs_png": 3.0}
    recs = [dict(base, task=t, period=2, ratio=60.0) for t in bandwidth.PAPER_TASKS]
    assert all(met for _, met, _ in bandwidth.check_targets(recs))
    recs[-1] = dict(recs[-1], ratio=7.0, vs_png=1.2)                    # walker_run misses two targets
    met = [m for _, m, _ in bandwidth.check_targets(recs)]
    assert met == [False, True, True, False], met


def test_render_fast_benchmark_and_cli_dispatch(tmp_path):
    out = tmp_path / "rf.json"
    assert cli.main(["render-fast", "--tasks", "cheetah_run", "--frames", "2", "--json", str(out)]) == 0
    (r,) = json.loads(out.read_text())
    assert r["task"] == "cheetah_run" and r["faithful_ms"] > 0 and r["fast_ms"] > 0
    assert 0 < r["mean_abs_diff"] < 255
    assert cli.main(["no-such-bench"]) == 2
    assert cli.main([]) == 2 and cli.main(["--help"]) == 0
    assert render_fast.PAPER_TASKS == bandwidth.PAPER_TASKS
