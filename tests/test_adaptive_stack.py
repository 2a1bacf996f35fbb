"""Adaptive masking end to end (issue 20): an adaptive DMC edge's published chunks pass the cloud's
ingest (the real decode, rules and store, over the in-process network) and the replay pads them
back to what the policy saw; `selfdreamer-train --set env.mask=adaptive` trains at the debug preset."""
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

from selfdreamer.cloud.replay import Replay
from selfdreamer.cloud.store import ChunkStore
from selfdreamer.common.config import load_config
from selfdreamer.deploy import single
from selfdreamer.edge import api
from selfdreamer.protocol.codec import ENVELOPE

from test_edge_api import QUICK, cloud_for, edge_kw

ADAPTIVE = ["env.mask=adaptive", "env.render=fast", "env.mask_threshold=1.5", "env.mask_max_gap=3"]


def test_an_adaptive_edge_s_chunks_pass_the_cloud_s_ingest_and_pad_back(tmp_path):
    net, cloud = cloud_for(tmp_path, "reacher_easy")
    seen = []
    kw = edge_kw(net, tmp_path)
    kw["overrides"] = QUICK + ADAPTIVE + ["env.time_limit=60", "edge.chunk_steps=8"]
    with api.Edge(task="reacher_easy", preset="debug", seed=3, **kw) as edge:
        assert (edge.env.mask, edge.env.period, edge.env.judge.mode) == ("adaptive", 3, "low")
        seen = list(edge.steps(episodes=1))
        assert edge.wait_acked()
        counters = edge.counters()
        assert counters["mask_period"] == 3 and counters["rejected"] == 0
        kept_now = sum(s.kept for s in seen)           # the adaptive rule's totals, in the statistics
        assert counters["mask_judged_steps"] == len(seen) and counters["mask_kept_frames"] == kept_now
        assert 1 <= counters["mask_forced_frames"] <= kept_now and counters["mask_threshold"] == 1.5
        episode_id = edge.process.episode_log[0][0]
    assert cloud.results and all(r.status == "stored" for r in cloud.results)
    chunks = [cloud.store.load(e) for e in cloud.store.entries()]
    assert len(chunks) == 4 and {(c.mask, c.period) for c in chunks} == {("adaptive", 3)}
    for e in cloud.store.entries():                   # adaptive chunks travel as format version 2
        with open(e.path, "rb") as fh:
            assert ENVELOPE.unpack_from(fh.read())[1] == 2
    kept = [s.kept for s in seen]
    assert len(seen) == 31 and kept[0] and 10 < sum(kept) < 31
    ep = Replay(cloud.store).padded_episode(episode_id)
    assert np.array_equal(np.stack([s.obs for s in seen]), ep["image"])
    assert ep["kept"].tolist() == kept


def test_selfdreamer_train_runs_with_the_adaptive_rule(tmp_path, capsys):
    from test_single import TINY
    from selfdreamer.common.metrics import read_metrics
    logdir = tmp_path / "run"
    sets = [o for o in TINY if "mask_period" not in o] + ["env.mask=adaptive", "env.mask_budget=400",
                                                          "agent.mask_aware=true"]
    args = ["--preset", "debug", "--steps", "60", "--logdir", str(logdir), "--quiet"] + \
        [x for o in sets for x in ("--set", o)]
    assert single.main(args) == 0                      # selfdreamer-train --set env.mask=adaptive ...
    assert "done: env_step 60" in capsys.readouterr().err
    cfg = load_config(file=logdir / "config.yaml")
    assert (cfg.env.mask, cfg.env.mask_budget, cfg.agent.mask_aware) == ("adaptive", "400", True)
    chunks = list(ChunkStore(os.path.join(logdir, "store")).iter_chunks(include_eval=False))
    assert len(chunks) == 3 and all(c.mask == "adaptive" and c.period == 4 for c in chunks)
    assert all(c.kept_index[0] == 0 and np.diff(np.append(c.kept_index, 11)).max() <= 4 for c in chunks)
    stats = [r for r in read_metrics(os.path.join(logdir, "metrics.jsonl")) if "loss/model_loss" in r]
    assert stats and all(np.isfinite(r["loss/model_loss"]) for r in stats)
