"""`selfdreamer-export minari` (deploy/export/): a real run's store out as a Minari dataset.

The store is a real one: `selfdreamer-train` at the debug preset (reacher_easy, P=2, 4 episodes of
10 policy steps, each in 3 chunks), plus an episode whose later chunks never arrived and an eval
chunk, neither of which may be exported. Both modes are written, loaded back with
`minari.load_dataset`, and every episode's actions, rewards and kept frames are compared bit for
bit with the chunks in the store (read here straight from the store, not through the exporter's
reader), the padding of masked steps with the last kept frame, and the metadata. Then the
refusals (no store, a bad or taken id, a run still going), and that the export streams: an episode
is read only once the one before is written.
"""
import dataclasses
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from selfdreamer.cloud.store import ChunkStore
from selfdreamer.deploy import single
from selfdreamer.deploy.export import cli as export

import minari                                # the export extra (the test extra has it too)

from test_single import tiny  # noqa: E402

ID = "selfdreamer/reacher_easy-p2-v0"


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    logdir = str(tmp_path_factory.mktemp("export") / "run")
    single.train(tiny(80, "edge.chunk_steps=4", "train.eval_every=1000000"), logdir, echo=False)
    store = ChunkStore(os.path.join(logdir, "store"))
    first = [c for c in store.iter_chunks() if c.chunk_index == 0]
    assert len(first) == 4 and all(c.chunk_count == 3 for c in first)
    store.put(dataclasses.replace(first[0], episode_id="partial-ep"))        # chunks 1 and 2 never came
    store.put(dataclasses.replace(first[1], episode_id="eval-ep", eval=True))
    return logdir


def stored(logdir):
    """episode id -> (actions, rewards, discounts, kept steps, kept frames) of the complete training
    episodes, in arrival order, from the store's chunks."""
    store = ChunkStore(os.path.join(logdir, "store"))
    by_episode = {}
    for chunk in store.iter_chunks(include_eval=False):
        by_episode.setdefault(chunk.episode_id, []).append(chunk)
    out = {}
    for eid, chunks in by_episode.items():
        if len(chunks) != chunks[0].chunk_count:
            continue
        chunks.sort(key=lambda c: c.first_step)
        out[eid] = (np.concatenate([c.actions for c in chunks]), np.concatenate([c.rewards for c in chunks]),
                    np.concatenate([c.discounts for c in chunks]), np.concatenate([c.kept_index for c in chunks]),
                    np.concatenate([c.frames for c in chunks]))
    return out


def _load(root, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", root)
    return minari.load_dataset(ID)


@pytest.mark.parametrize("mode", ["padded", "kept"])
def test_both_modes_load_back_bit_for_bit(run, tmp_path, monkeypatch, capsys, mode):
    root = str(tmp_path / "datasets")
    assert export.main(["minari", run, "--dataset-id", ID, f"--{mode}", "--out", root]) == 0
    out = capsys.readouterr().out
    assert f"wrote {ID} to {os.path.join(root, ID)}: 4 episodes, 40 steps of reacher_easy at P=2, {mode} " \
           "observations" in out and "skipped 1 incomplete, 0 unreadable, 0 too short episode(s)" in out, out
    dataset = _load(root, monkeypatch)
    truth = stored(run)
    assert len(truth) == 4 and dataset.total_episodes == 4 and dataset.total_steps == 40
    metas = list(dataset.storage.get_episode_metadata(range(4)))
    assert [m["episode_id"] for m in metas] == list(truth)                    # arrival order, the partial one out
    for episode, meta in zip(dataset.iterate_episodes(), metas):
        actions, rewards, discounts, kept_index, frames = truth[meta["episode_id"]]
        n = len(rewards) - 1                                                   # policy steps (the reset first)
        assert episode.actions.dtype == np.float32 and np.array_equal(episode.actions, actions[1:])
        assert episode.rewards.dtype == np.float32 and np.array_equal(episode.rewards, rewards[1:])
        assert not episode.terminations.any() and (discounts == 1).all()       # reacher ends by its time limit
        assert episode.truncations.tolist() == [False] * (n - 1) + [True]
        if mode == "padded":
            images = episode.observations
        else:
            images = episode.observations["image"]
            flags = episode.observations["kept"]
            assert flags.tolist() == [int(i in kept_index) for i in range(n + 1)]
        assert images.shape == (n + 1, 64, 64, 3) and images.dtype == np.uint8
        assert np.array_equal(images[kept_index], frames)                     # the kept frames, bit for bit
        for i in range(n + 1):
            if i not in kept_index:
                source = frames[np.searchsorted(kept_index, i) - 1]          # the last kept frame before i
                assert np.array_equal(images[i], source if mode == "padded" else np.zeros_like(source)), i
        assert meta["mask_period"] == 2 and meta["task"] == "reacher_easy" and meta["chunks"] == 3
    info = dataset.storage.metadata
    assert info["task"] == "reacher_easy" and info["mask_period"] == 2 and info["observations"] == mode
    assert info["run_config"]["env.mask_period"] == 2 and info["run_config"]["preset"] == "debug"
    assert info["algorithm_name"] == "selfdreamer" and info["jpeg_encoding"] is False
    assert info["source"] == os.path.abspath(run)


def test_refusals_are_one_line_and_write_nothing(run, tmp_path, monkeypatch, capsys):
    root = str(tmp_path / "datasets")
    empty = str(tmp_path / "empty")
    os.makedirs(empty)
    assert export.main(["minari", empty, "--dataset-id", ID, "--out", root]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"selfdreamer-export: {empty}: no chunk store there (looked for {empty}/store and "
                   f"{empty}/cloud/store; allowed: the --logdir of a selfdreamer-cloud or selfdreamer-train run, "
                   "or of selfdreamer-launch)"]
    assert export.main(["minari", run, "--dataset-id", "selfdreamer/no version", "--out", root]) == 2
    assert "not a Minari dataset id" in capsys.readouterr().err
    assert not os.path.exists(os.path.join(root, "selfdreamer"))
    with pytest.raises(SystemExit) as usage:
        export.main(["minari", run, "--dataset-id", ID, "--padded", "--kept"])
    assert usage.value.code == 2
    capsys.readouterr()
    from selfdreamer.common.runlock import RunLock
    with RunLock(run, "selfdreamer-train"):                                  # the run still going
        assert export.main(["minari", run, "--dataset-id", ID, "--out", root]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"selfdreamer-export: {run}: in use by selfdreamer-train (pid "), err
    assert not os.path.exists(os.path.join(root, "selfdreamer"))

    assert export.main(["minari", run, "--dataset-id", ID, "--kept", "--out", root]) == 0
    assert export.main(["minari", run, "--dataset-id", ID, "--out", root]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        f"selfdreamer-export: --dataset-id {ID}: a dataset is already at {os.path.join(root, ID)} (allowed: another "
        "id or version, or --force to replace it)"]
    assert _load(root, monkeypatch).storage.metadata["observations"] == "kept"      # untouched
    assert export.main(["minari", run, "--dataset-id", ID, "--out", root, "--force"]) == 0
    dataset = _load(root, monkeypatch)
    assert dataset.storage.metadata["observations"] == "padded" and dataset.total_episodes == 4
    assert sorted(os.listdir(os.path.join(root, "selfdreamer"))) == ["namespace_metadata.json", "reacher_easy-p2-v0"]


def test_the_store_is_streamed_one_episode_at_a_time(run, tmp_path, monkeypatch):
    from minari.dataset.minari_storage import MinariStorage
    events = []
    load, new = ChunkStore.load, MinariStorage.new

    def loading(self, entry):
        events.append(("read", entry.episode_id))
        return load(self, entry)

    def storage(*a, **k):
        made = new(*a, **k)
        update = made.update_episodes

        def written(buffers):
            events.append(("write", None))
            return update(buffers)
        made.update_episodes = written
        return made
    monkeypatch.setattr(ChunkStore, "load", loading)
    monkeypatch.setattr(MinariStorage, "new", storage)
    assert export.main(["minari", run, "--dataset-id", ID, "--out", str(tmp_path)]) == 0
    # each episode's chunks are read, then it is written, before the next episode is read
    order = [eid for kind, eid in events if kind == "read"]
    episodes = list(dict.fromkeys(order))
    assert len(episodes) == 5                                                 # 4 complete and the partial one
    expected = []
    for eid in episodes:
        expected += [("read", eid)] * order.count(eid) + ([("write", None)] if eid != "partial-ep" else [])
    assert events == expected
