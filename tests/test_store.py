"""ChunkStore: durable, deduplicated (also across processes), rebuilt from disk, robust to debris."""
import multiprocessing as mp
import os

import numpy as np
import pytest

from selfdreamer.cloud.store import ChunkStore, chunk_key, parse_key
from selfdreamer.protocol import EpisodeChunk, decode, encode


def make_chunk(episode_id="edge0-ep0", chunk_index=0, first_step=0, steps=6, episode_steps=6,
               period=2, eval=False, size=8, seed=0):
    rng = np.random.default_rng(seed)
    kept = np.arange(first_step, first_step + steps)
    kept = kept[kept % period == 0].astype(np.int32)
    return EpisodeChunk(
        run_id="run", edge_id="edge0", episode_id=episode_id, chunk_index=chunk_index,
        chunk_count=max(1, -(-episode_steps // steps)), policy_version=-1, task="reacher_easy",
        period=period, phase=0, first_step=first_step, episode_steps=episode_steps, eval=eval,
        actions=rng.uniform(-1, 1, (steps, 2)).astype(np.float32),
        rewards=rng.uniform(0, 1, steps).astype(np.float32),
        discounts=np.ones(steps, np.float32), kept_index=kept,
        frames=rng.integers(0, 256, (len(kept), size, size, 3), dtype=np.uint8))


def test_put_stores_exact_bytes_once_and_rebuilds_in_arrival_order(tmp_path):
    store = ChunkStore(tmp_path)
    chunks = [make_chunk(f"ep{e}", seed=e) for e in (3, 1, 2)] + [make_chunk("ep9", eval=True)]
    raws = [encode(c) for c in chunks]
    assert [store.put(c, r) for c, r in zip(chunks, raws)] == ["stored"] * 4
    assert store.put(chunks[0], raws[0]) == "duplicate"
    assert store.put(chunks[1]) == "duplicate"
    assert store.read_bytes("ep3", 0) == raws[0]
    assert store.counters() == {"chunks": 4, "episodes": 4, "bytes": sum(map(len, raws)),
                                "eval_chunks": 1, "quarantined": 0}

    again = ChunkStore(tmp_path)
    assert again.counters() == store.counters()
    assert [c.episode_id for c in again.iter_chunks()] == ["ep3", "ep1", "ep2", "ep9"]
    assert [c.episode_id for c in again.iter_chunks(include_eval=False)] == ["ep3", "ep1", "ep2"]
    assert list(again.iter_chunks())[1] == chunks[1]
    assert again.put(chunks[2], raws[2]) == "duplicate"
    assert ("ep1", 0) in again and ("ep1", 1) not in again
    # new chunks after a reopen continue the sequence
    assert again.put(make_chunk("ep4")) == "stored"
    assert [e.episode_id for e in ChunkStore(tmp_path).entries()][-1] == "ep4"


def test_keys_round_trip_odd_ids():
    for eid in ["a", "edge-1.x_y", "with~tilde/slash é", "." * 128]:
        assert parse_key(chunk_key(eid, 7)) == (eid, 7)
    for bad in ["", None]:
        with pytest.raises(ValueError):
            chunk_key(bad, 0)
    with pytest.raises(ValueError, match="chunk_index"):
        chunk_key("ep", -1)


def test_debris_is_cleaned_and_corrupt_files_are_quarantined(tmp_path, caplog):
    store = ChunkStore(tmp_path)
    good, bad = make_chunk("good"), make_chunk("bad", seed=1)
    store.put(good)
    store.put(bad)
    # a dead writer's temporary file, and a live one's (this test process) that must survive
    dead = tmp_path / "tmp" / "999999999-dead.tmp"
    dead.write_bytes(b"half a chunk")
    # corrupt the committed file in place (the order link is the same inode)
    path = tmp_path / "chunks" / (chunk_key("bad", 0) + ".chunk")
    data = bytearray(path.read_bytes())
    data[len(data) // 2:] = b"\0" * (len(data) - len(data) // 2)
    path.write_bytes(bytes(data))

    reopened = ChunkStore(tmp_path)
    assert not dead.exists()
    assert reopened.counters()["chunks"] == 2
    loaded = list(reopened.iter_chunks())                  # never raises
    assert [c.episode_id for c in loaded] == ["good"]
    assert reopened.counters()["chunks"] == 1 and reopened.counters()["quarantined"] == 1
    assert len(os.listdir(tmp_path / "quarantine")) == 1
    assert "quarantining" in caplog.text
    # the key is free again, so the edge's retry of the real chunk is stored
    assert reopened.put(bad) == "stored"
    assert [c.episode_id for c in ChunkStore(tmp_path).iter_chunks()] == ["good", "bad"]


def test_crash_between_the_two_links_is_repaired_on_open(tmp_path):
    store = ChunkStore(tmp_path)
    store.put(make_chunk("first"))
    store.put(make_chunk("second"))
    # simulate a crash after the commit link but before the order link of "second"
    for name in os.listdir(tmp_path / "order"):
        if "second" in name:
            os.unlink(tmp_path / "order" / name)
    # and a stale order entry whose chunk never got committed
    os.link(tmp_path / "chunks" / (chunk_key("first", 0) + ".chunk"),
            tmp_path / "order" / f"{99:012d}.t.{chunk_key('ghost', 0)}")
    reopened = ChunkStore(tmp_path)
    assert [e.episode_id for e in reopened.entries()] == ["first", "second"]
    assert len(os.listdir(tmp_path / "order")) == 2
    assert reopened.put(make_chunk("second")) == "duplicate"


def _writer(root, order, queue):
    store = ChunkStore(root)
    out = []
    for e in order:
        chunk = make_chunk(f"ep{e}", seed=e)
        out.append((e, store.put(chunk, encode(chunk))))
    queue.put(out)


def test_concurrent_processes_dedupe_race_free(tmp_path):
    ctx = mp.get_context("fork")
    queue = ctx.Queue()
    n = 12
    orders = [list(range(n)), list(reversed(range(n))), [(i * 5) % n for i in range(n)]]
    procs = [ctx.Process(target=_writer, args=(str(tmp_path), o, queue)) for o in orders]
    for p in procs:
        p.start()
    results = [queue.get(timeout=60) for _ in procs]
    for p in procs:
        p.join(timeout=60)
        assert p.exitcode == 0
    stored = sorted(e for r in results for e, status in r if status == "stored")
    assert stored == list(range(n))                        # each chunk stored by exactly one writer
    assert all(s in ("stored", "duplicate") for r in results for _, s in r)
    store = ChunkStore(tmp_path)
    entries = store.entries()
    assert sorted(e.episode_id for e in entries) == sorted(f"ep{i}" for i in range(n))
    assert len({e.seq for e in entries}) == n              # distinct sequence numbers
    for chunk in store.iter_chunks():
        assert chunk == make_chunk(chunk.episode_id, seed=int(chunk.episode_id[2:]))
    assert os.listdir(tmp_path / "tmp") == []


def test_refresh_sees_other_writers(tmp_path):
    reader, writer = ChunkStore(tmp_path), ChunkStore(tmp_path)
    writer.put(make_chunk("a"))
    assert len(reader) == 0
    new = reader.refresh()
    assert [e.episode_id for e in new] == ["a"] and len(reader) == 1
    assert reader.refresh() == []
    assert decode(reader.read_bytes("a", 0)) == make_chunk("a")


@pytest.mark.parametrize("fail", ["write", "fsync"])
def test_a_failed_write_leaves_no_partial_file_names_the_path_and_the_store_goes_on(tmp_path, monkeypatch, fail):
    """Fault injection at the I/O layer: ENOSPC on write or fsync of a chunk's temporary file."""
    import builtins
    import errno
    from selfdreamer.cloud import store as store_module
    store = ChunkStore(tmp_path / "s")

    def full(*_):
        raise OSError(errno.ENOSPC, "No space left on device")

    class FullFile:                                  # the first bytes land, then the disk is full
        def __init__(self, path, mode):
            self.fh = builtins.open(path, mode)

        def write(self, data):
            self.fh.write(bytes(data[:10]))
            self.fh.flush()
            full()

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.fh.close()

    with monkeypatch.context() as m:
        if fail == "fsync":
            m.setattr(store_module.os, "fsync", full)
        else:
            m.setattr(store_module, "open", FullFile, raising=False)
        with pytest.raises(OSError) as info:
            store.put(make_chunk("edge0-ep1"))
    assert info.value.errno == errno.ENOSPC and str(tmp_path / "s" / "tmp") in str(info.value)
    assert "cannot store chunk edge0-ep1" in str(info.value)
    assert os.listdir(tmp_path / "s" / "tmp") == []                 # no partial file left behind
    assert store.put(make_chunk("edge0-ep1")) == "stored"            # space came back: it goes on
    assert ("edge0-ep1", 0) in ChunkStore(tmp_path / "s")
