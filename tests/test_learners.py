"""Several learner ranks (cloud/ranks.py, follower.py; `selfdreamer-cloud --learners N`), on CPU with gloo.

1. Two ranks with batches B1 and B2 compute, and step with, the gradient one learner computes on
   the concatenated batch [B1; B2]. What is compared, and why it is exact up to float rounding:
   agent.algo=dreamer with agent.kl.free=0 and every noise draw replaced by zeros (posterior and
   prior samples are their means, the actor's samples its mean, the entropy estimate
   deterministic). Then every loss is a mean of per-sequence terms over equal halves, so the mean
   over [B1; B2] is the average of the two halves' means, and so is its gradient: what the
   all-reduce hands each optimiser. (The free-nats clamp of the mean KL, the Sinkhorn
   normalisation of the prototype algorithms and TPC's in-batch negatives couple the sequences
   of a batch, and noise drawn for 2B rows cannot be split into two B-row draws: those are not
   comparable this way.) Both ranks start from rank 0's state (SYNC), and we check the averaged
   gradients of all three optimisers, the parameters after two updates and the losses.
2. With the default algorithm (selfdreamer, noise on, a different noise seed and batch per rank)
   the ranks' parameters stay bit-identical over updates and they report the same metrics.
3. The control messages, byte and config broadcasts, and the torchrun/spawn placement and config
   rules.
4. Real processes: `--learners 2` with a rank SIGKILLed stops the cloud promptly with a line naming
   the rank (exit 1); under torchrun (2 CPU processes) both ranks train every update of a stored
   replay; the end-to-end run (slow) trains, publishes to an edge, survives the kill of a rank and
   resumes from its checkpoint with every acknowledged chunk in the store.
"""
import json
import os
import re
import signal
import subprocess
import sys
import time

os.environ.setdefault("ZENOH_RUNTIME", "(rx: (worker_threads: 4))")
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest
import torch

from selfdreamer.cloud import ranks
from selfdreamer.common.config import ConfigError, load_config

from test_learner import A, _batch  # noqa: E402  (the same synthetic batches)


def _cfg(*extra):
    return load_config("debug", overrides=["train.threads=1", *extra])


def _concat(*batches):
    return {k: np.concatenate([b[k] for b in batches], 0) for k in batches[0]}


def _params(learner):
    return {f"{m}.{n}": p.detach().clone().numpy() for m, mod in learner.modules.items()
            for n, p in mod.state_dict().items()}


def _record_grads(learner, local=None):
    """Append each optimiser step's gradients (after averaging and clipping) to a list per optimiser;
    with `local`, also the gradients before the all-reduce."""
    seen = {"model": [], "actor": [], "critic": []}
    for name in seen:
        opt = getattr(learner, f"{name}_opt")
        step = opt.adam.step

        def wrapped(*a, _opt=opt, _name=name, _step=step, **k):
            seen[_name].append([p.grad.detach().clone().numpy() for p in _opt.params if p.grad is not None])
            return _step(*a, **k)
        opt.adam.step = wrapped
        if local is not None and opt.reduce is not None:
            reduce, local[name] = opt.reduce, []

            def before(grads, _reduce=reduce, _name=name):
                local[_name].append([g.detach().clone().numpy() for g in grads])
                _reduce(grads)
            opt.reduce = before
    return seen


def _zero_noise():
    """Every Gaussian draw of the learner (RSSM samples, actor samples, entropy estimate) -> 0."""
    torch.randn_like = lambda x, *a, **k: torch.zeros_like(x, *a, **k)
    torch.randn = lambda *size, **k: torch.zeros(*size, **{n: v for n, v in k.items() if n != "generator"})


def _group_checks(group):
    """Run in each of two spawned ranks (ranks.run_local); returns what the tests compare."""
    from selfdreamer.cloud.learn import Learner
    out = {"rank": group.rank}

    # 3. control and broadcasts
    out["control"] = group.control(ranks.UPDATE, 6, 41) if group.main else group.control(ranks.WAIT, 0, 0)
    out["empty"] = group.broadcast_bytes(b"" if group.main else None)
    shared = group.share_config(_cfg("train.batch=3", "cloud.learners=2") if group.main else None)
    out["config"] = (shared.train.batch, shared.cloud.learners, shared.preset)

    # 2. the default algorithm, noise on: ranks stay identical
    cfg = _cfg()
    learner = Learner.of(cfg, A, "cpu", seed=ranks.rank_seed(0, group.rank, 0) if group.rank else 0, group=group)
    if not group.main:
        before = _params(learner)["policy.actor.mean.weight"]
    learner.load_state_dict(group.broadcast_state(learner.state_dict() if group.main else None), rng=False)
    local = {}
    _record_grads(learner, local)
    out["synced_differs"] = not group.main and not np.array_equal(before,
                                                                  _params(learner)["policy.actor.mean.weight"])
    out["default_metrics"] = [learner.update(_batch(cfg, 10 * i + group.rank)) for i in range(3)]
    out["default_params"] = _params(learner)
    out["default_local_model_grad"] = local["model"][0][0]

    # 1. dreamer, no free nats, zero noise: two halves == the concatenated batch
    cfg = _cfg("agent.algo=dreamer", "agent.kl.free=0")
    b1, b2 = _batch(cfg, 1), _batch(cfg, 2)
    learner = Learner.of(cfg, A, "cpu", seed=group.rank * 7 + 3, group=group)
    learner.load_state_dict(group.broadcast_state(learner.state_dict() if group.main else None), rng=False)
    ref = Learner.of(cfg, A, "cpu", seed=3) if group.main else None      # rank 0's start, no group
    _zero_noise()
    local = {}
    grads = _record_grads(learner, local)
    mine = (b1, b2)[group.rank]
    out["dp_metrics"] = [learner.update(mine) for _ in range(2)]
    out["dp_grads"], out["dp_local"], out["dp_params"] = grads, local, _params(learner)
    if ref is not None:
        ref_grads = _record_grads(ref)
        both = _concat(b1, b2)
        out["ref_metrics"] = [ref.update(both) for _ in range(2)]
        out["ref_grads"], out["ref_params"] = ref_grads, _params(ref)
    return out


@pytest.fixture(scope="module")
def two_ranks():
    return ranks.run_local(2, _group_checks, timeout_s=240)


def _close(a, b, what):
    np.testing.assert_allclose(a, b, rtol=2e-4, atol=1e-6, err_msg=what)


def test_two_ranks_step_like_one_learner_on_the_concatenated_batch(two_ranks):
    r0, r1 = two_ranks
    for name in ("model", "actor", "critic"):
        for step in range(2):
            for i, (g0, g1, ref) in enumerate(zip(r0["dp_grads"][name][step], r1["dp_grads"][name][step],
                                                  r0["ref_grads"][name][step])):
                assert np.array_equal(g0, g1), (name, step, i)     # the all-reduce gives both the same bytes
                _close(g0, ref, f"{name} optimiser, update {step}, gradient {i}")
    # the halves alone are not the whole: the comparison would catch a missing or summed reduction
    local, ref = r0["dp_local"]["model"][0], r0["ref_grads"]["model"][0]
    assert max(np.abs(a - b).max() / (np.abs(b).max() + 1e-12) for a, b in zip(local, ref)) > 1e-2
    assert set(r0["dp_params"]) == set(r0["ref_params"])
    for n in r0["ref_params"]:
        assert np.array_equal(r0["dp_params"][n], r1["dp_params"][n]), n
        _close(r0["dp_params"][n], r0["ref_params"][n], n)
    for mine, ref in zip(r0["dp_metrics"], r0["ref_metrics"]):
        for k in ref:
            if k.endswith(("_loss", "_grad_norm")):
                assert mine[k] == pytest.approx(ref[k], rel=1e-4, abs=1e-6), k


def test_ranks_stay_identical_with_noise_and_report_the_same_metrics(two_ranks):
    r0, r1 = two_ranks
    assert r1["synced_differs"]                 # rank 1 started elsewhere and took rank 0's state
    assert r0["default_metrics"] == r1["default_metrics"]
    for n in r0["default_params"]:
        assert np.array_equal(r0["default_params"][n], r1["default_params"][n]), n
    assert not np.array_equal(r0["default_local_model_grad"], r1["default_local_model_grad"])


def test_control_and_broadcasts(two_ranks):
    for r in two_ranks:
        assert r["control"] == (ranks.UPDATE, 6, 41)
        assert r["empty"] == b""
        assert r["config"] == (3, 2, "debug")


def test_placement_devices_and_config_rules():
    assert ranks.from_env({}) is None
    p = ranks.from_env({"RANK": "1", "WORLD_SIZE": "4", "LOCAL_RANK": "1", "LOCAL_WORLD_SIZE": "2"})
    assert (p.rank, p.world, p.local_rank, p.local_world, p.spawned) == (1, 4, 1, 2, False)
    assert ranks.from_env({"RANK": "0", "WORLD_SIZE": "2", ranks.PARENT_ENV: "1"}).spawned
    with pytest.raises(ValueError, match="RANK=2 WORLD_SIZE=2"):
        ranks.from_env({"RANK": "2", "WORLD_SIZE": "2"})
    assert ranks.rank_device("cuda", 3, 4) == "cuda:3"
    assert ranks.rank_device("cuda", 0, 1) == "cuda" and ranks.rank_device("cpu", 1, 2) == "cpu"
    assert ranks.rank_seed(0, 1, 0) != ranks.rank_seed(0, 2, 0) != ranks.rank_seed(0, 1, 5)
    with pytest.raises(ConfigError, match="cloud.learners: must be >= 1"):
        load_config("debug", overrides=["cloud.learners=0"])
    with pytest.raises(ConfigError, match=r"train.device: 'cuda:1' with cloud.learners 2 \(allowed"):
        load_config("debug", overrides=["cloud.learners=2", "train.device=cuda:1"])
    with pytest.raises(ConfigError, match="cloud.learner_timeout_s"):
        load_config("debug", overrides=["cloud.learner_timeout_s=0"])
    from selfdreamer.cloud import cli
    args = cli.parse_args(["--preset", "debug", "--learners", "2"])
    assert cli.build_config(args).cloud.learners == 2
    torchrun = ranks.Placement(0, 4, 0, 4, spawned=False)
    with pytest.raises(ConfigError, match=r"--learners 2 but torchrun started 4 ranks"):
        cli.build_config(args, torchrun)
    assert cli.build_config(cli.parse_args(["--preset", "debug"]), torchrun).cloud.learners == 4


def test_metrics_fields_name_the_learners():
    from selfdreamer.cloud.telemetry.schema import METRICS_FIELDS, named
    assert {"learners", "allreduce_s"} <= set(METRICS_FIELDS)
    assert set(named("group", ranks.single_counters())) == {"learners", "allreduce_s"}


# ---------------------------------------------------------------------------------------------
# 4: real processes

from test_integration import CLOUD_SET, Procs, edge_args, expected_chunks, records, sets, stored_chunks, \
    summary, wait_until  # noqa: E402


def _free_port():
    from selfdreamer.deploy.relay import free_port
    return free_port()


def _cloud(run, logdir, port, workers=1, extra=()):
    return ["selfdreamer.cloud.cli", "--preset", "debug", "--run-id", run, "--logdir", logdir, "--learners", "2",
            "--workers", str(workers), "--deadline", "200", "--listen", f"tcp/127.0.0.1:{port}",
            "--log-level", "INFO", *sets(CLOUD_SET + list(extra))]


def _rank_pid(log):
    m = re.search(r"learner rank 1 started \(pid (\d+)\)", log)
    return int(m.group(1)) if m else None


def _alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:                                   # a zombie of ours is gone too
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(") ")[1][0] != "Z"
    except OSError:
        return False


def _kill_rank_and_wait(procs, name, timeout=30.0):
    pid = _rank_pid(procs.log(name))
    assert pid and _alive(pid), procs.tail()
    os.kill(pid, signal.SIGKILL)
    t0 = time.monotonic()
    rc = procs.wait(name, timeout)
    took = time.monotonic() - t0
    lines = [ln for ln in procs.log(name).splitlines() if ln.startswith("selfdreamer-cloud:")]
    return rc, took, lines, pid


def test_rank_sigkilled_stops_the_cloud_promptly_naming_it(tmp_path):
    folder, port = str(tmp_path), _free_port()
    procs = Procs(folder)
    try:
        procs.start("cloud", _cloud("lk", os.path.join(folder, "cloud"), port, workers=0))
        wait_until(lambda: "cloud serving run" in procs.log("cloud"), 90, procs, "the cloud to start")
        rc, took, lines, pid = _kill_rank_and_wait(procs, "cloud")
        assert rc == 1, procs.tail()
        assert took < 15, (took, procs.tail())
        assert lines == [f"selfdreamer-cloud: learner rank 1 (pid {pid}) died (killed by SIGKILL): the learner "
                         "group stops without a final checkpoint; restart the cloud to resume from its last "
                         "checkpoint"], procs.tail()
    finally:
        procs.close()


def stored_replay(logdir, run="tr"):
    """A store of 4 episodes of 51 steps at `logdir`/store: 200 policy steps, prefill 50 (debug),
    then 0.2 updates per step."""
    from selfdreamer.cloud.store import ChunkStore
    from test_transport_cloud import make_chunk
    store = ChunkStore(os.path.join(logdir, "store"))
    for i in range(4):
        store.put(make_chunk(f"e1-ep{i}", steps=51, run=run))


def torchrun_cloud(launch, logdir, run="tr", extra=()):
    """`torchrun LAUNCH... -m selfdreamer.cloud.cli` at the debug preset on a stored replay, done once
    the stored steps are trained on (train.steps)."""
    torchrun = os.path.join(os.path.dirname(sys.executable), "torchrun")
    return [torchrun, *launch, "-m", "selfdreamer.cloud.cli", "--preset", "debug", "--run-id", run,
            "--workers", "0", "--logdir", logdir, "--deadline", "90", "--listen", f"tcp/127.0.0.1:{_free_port()}",
            *sets(["train.threads=1", "cloud.stats_every_s=0.5", "train.steps=400", *extra])]


def test_torchrun_ranks_train_on_a_stored_replay_in_step(tmp_path):
    """Under torchrun (CPU, gloo) the group is torchrun's: rank 0 serves, both train every update."""
    logdir = str(tmp_path / "cloud")
    stored_replay(logdir)
    cmd = torchrun_cloud(["--nproc-per-node", "2", "--master-port", str(_free_port())], logdir)
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=150, start_new_session=True)
    out = done.stdout + done.stderr
    assert done.returncode == 0, out[-4000:]
    last = records(logdir)[-1]
    assert last["learners"] == 2 and last["updates"] >= 5, last
    m = re.search(r"rank1 selfdreamer.cloud.follower: learner rank 1: stopping after (\d+) updates", out)
    assert m and int(m.group(1)) == last["updates"], out[-4000:]     # rank 1 took part in every update
    assert "learners: 2" in open(os.path.join(logdir, "config.yaml")).read()


@pytest.mark.slow
def test_learners_2_train_publish_survive_a_rank_kill_and_resume(tmp_path):
    folder, run, port = str(tmp_path), "lr2", _free_port()
    logdir = os.path.join(folder, "cloud")
    procs = Procs(folder)
    try:
        procs.start("cloud1", _cloud(run, logdir, port))
        wait_until(lambda: "cloud serving run" in procs.log("cloud1"), 90, procs, "the cloud to start")
        procs.start("e1", edge_args(run, f"tcp/127.0.0.1:{port}", "e1", 2, 3, 16, folder))
        ckpt = os.path.join(logdir, "checkpoint.pt.json")

        def trained():
            r = records(logdir)
            return os.path.exists(ckpt) and r and r[-1]["policy_version"] >= 2 and r[-1]["updates"] >= 8
        wait_until(trained, 150, procs, "updates, a checkpoint and published weights")
        last = records(logdir)[-1]
        assert last["learners"] == 2 and last["allreduce_s"] > 0, last
        assert "learner state sent to 1 rank(s)" in procs.log("cloud1")
        rc, took, lines, pid = _kill_rank_and_wait(procs, "cloud1")
        assert rc == 1 and took < 20 and len(lines) == 1 and f"learner rank 1 (pid {pid}) died" in lines[0], \
            (rc, took, procs.tail())
        with open(ckpt) as fh:
            meta = json.load(fh)
        before = set(stored_chunks(logdir)[1])
        n_before = len(records(logdir))
        assert procs.procs["e1"][0].poll() is None, "the edge must still be running"

        procs.start("cloud2", _cloud(run, logdir, port))
        wait_until(lambda: "cloud serving run" in procs.log("cloud2"), 90, procs, "the cloud to restart")
        assert f"resumed from {os.path.join(logdir, 'checkpoint.pt')}: {meta['updates']} updates" in procs.log("cloud2")
        assert procs.wait("e1", 200) == 0, procs.tail()
        s = summary(folder, "e1")
        assert s["counters"]["policy_version"] >= 1 and s["counters"]["swaps"] >= 1   # the edge got weights
        wait_until(lambda: any(r["policy_steps"] >= s["counters"]["steps"] for r in records(logdir)[n_before:]),
                   60, procs, "the restarted cloud to hold every step")
        wait_until(lambda: records(logdir)[-1]["updates"] > meta["updates"], 60, procs, "training to go on")
        pid2 = _rank_pid(procs.log("cloud2"))
        assert procs.stop("cloud2", 40) == 0, procs.tail()
        assert not _alive(pid2), "rank 1 outlived a clean stop"
        _, stored = stored_chunks(logdir)
        assert len(stored) == len(set(stored)) and set(stored) == expected_chunks(s)    # every ack kept, once
        assert before <= set(stored)
        after = records(logdir)[n_before:]
        assert after[0]["updates"] >= meta["updates"] and after[-1]["learners"] == 2
        assert after[-1]["policy_version"] > meta["policy_version"]
        assert "rank1 selfdreamer.cloud.follower: learner rank 1: stopping after" in procs.log("cloud2")
    finally:
        procs.close()
