"""The wire format's version 2 (issue 20): EpisodeChunk.mask says which rule made kept_index. An
adaptive chunk travels as version 2 and is checked by the adaptive rule; everything else still
has its version 1 bytes (a golden vector made by the encoder before version 2 existed), and the
cloud's ingest refuses a hostile adaptive chunk with a counted rejection."""
import dataclasses

import msgpack
import numpy as np
import pytest
import zstandard

from selfdreamer.cloud.ingest import IngestService, Rules, ingest_one
from selfdreamer.cloud.store import ChunkStore
from selfdreamer.cloud.workers import WorkerPool
from selfdreamer.protocol import Ack, EpisodeChunk, ProtocolError, decode, encode, keys
from selfdreamer.protocol import codec
from selfdreamer.protocol.testing import FakeNetwork

from test_protocol import rejects   # one checker of ProtocolError fields

RUN = "run-1"
# A period chunk (P=2, T=6, 4x4 frames) as the encoder of format version 1 wrote it, before
# version 2 existed (git a679f98, protocol/codec.py): its bytes must never change.
GOLDEN_V1 = bytes.fromhex(
    "5344524d01000101ed0100009002000089010000d35d18ef28b52ffd6090011d0f00d419de0011a672756e5f6964a572756e2d"
    "31a7656467655f6964a62d31aa657069736f64b32d303132333435363738396162ab6368756e6b5f696e64657800636f756e74"
    "01ae706f6c6963795f76657273696f6e03a47461736bab636865657461685f72756ea6706572696f6402a5706861736500aa66"
    "697273745f7374657000ad7306a46576616cc2a7616374696f6e7384a56474797065a33c6634a57368617065920602a66f6666"
    "73657400a66c656e67746830a772657761726491063018a964697348aa6b6570746903600ca66672616d657c75319403040470"
    "cc900080be000040be000000be000080bd3d0000003e0000403e0000803e0000a03e0000c03e0000e03e3f0000403f0000803f"
    "0000a0000002000000040102030405060708090a0b0c0d0e0f101112131415161718191a1b1c1d1e1f20212223242526272829"
    "2a2b2c2d2e2f3a3b3c3d3e3f404142434445464748494a4b4c4d4e4f505152535455565758595a5b5c5d5e5f60616263646566"
    "6768696a6b6c6d6e6f707172737475767778797a7b7c7d7e7f808182838485868788898a8b8c8d8e8f1d20d082993a2e060f90"
    "5d6423766808cfb940836e3c700adee42ef408e3b129365f9949244601f18746308c606b0b2d3397aced9b6fdcae012f890279"
    "60445d9c168831")


def golden_chunk() -> EpisodeChunk:
    T, period = 6, 2
    kept = np.arange(0, T, period, dtype=np.int32)
    frames = (np.arange(len(kept) * 4 * 4 * 3, dtype=np.uint32) % 251).astype(np.uint8).reshape(len(kept), 4, 4, 3)
    actions = (np.arange(T * 2, dtype=np.float32).reshape(T, 2) / 16 - 0.25).astype(np.float32)
    return EpisodeChunk(RUN, "edge-1", "edge-1-0123456789ab", 0, 1, 3, "cheetah_run", period, 0, 0, T, False,
                        actions, np.arange(T, dtype=np.float32) / 4, np.ones(T, np.float32), kept, frames)


def adaptive(kept=(0, 1, 4, 6, 9), first=0, T=12, max_gap=4, episode_steps=30, size=8, **kw) -> EpisodeChunk:
    rng = np.random.default_rng(first)
    kept = np.asarray(kept, np.int32)
    fields = dict(run_id=RUN, edge_id="e1", episode_id="e1-0123456789ab", chunk_index=0, chunk_count=3,
                  policy_version=-1, task="cheetah_run", period=max_gap, phase=0, first_step=first,
                  episode_steps=episode_steps, eval=False,
                  actions=rng.uniform(-1, 1, (T, 6)).astype(np.float32), rewards=np.ones(T, np.float32),
                  discounts=np.ones(T, np.float32), kept_index=kept,
                  frames=rng.integers(0, 256, (len(kept), size, size, 3), dtype=np.uint8), mask="adaptive")
    return EpisodeChunk(**{**fields, **kw})


def forge(msg: EpisodeChunk, version: int = 2, drop=(), add=None) -> bytes:
    """The bytes an encoder without validation would write for `msg` (any kept_index), as format
    `version`; `drop` leaves header fields out, `add` puts extra ones in."""
    header, arrays = codec._header(EpisodeChunk, dict(msg.__dict__), version)
    for name in drop:
        del header[name]
    header.update(add or {})
    head = msgpack.packb(header, use_bin_type=True)
    body = head + bytes(-len(head) % 8) + b"".join(a.tobytes() + bytes(-a.nbytes % 8) for a in arrays)
    return codec.pack_envelope(1, codec.FLAG_ZSTD, len(body), len(head),
                               zstandard.ZstdCompressor(level=3).compress(body), version)


def version_of(data: bytes) -> int:
    return codec.ENVELOPE.unpack_from(data)[1]


# ---------------------------------------------------------------- today's bytes, unchanged
def test_a_version_1_message_of_the_old_encoder_still_decodes_and_is_written_the_same():
    chunk = decode(GOLDEN_V1, expect=EpisodeChunk)
    assert chunk == golden_chunk() and chunk.mask == "period"
    assert encode(golden_chunk()) == GOLDEN_V1                    # period chunks keep version 1, byte for byte
    assert version_of(GOLDEN_V1) == 1 and codec.VERSIONS == (1, 2, 3) and codec.VERSION == 3


def test_only_an_adaptive_chunk_is_written_as_version_2():
    assert version_of(encode(golden_chunk())) == 1
    data = encode(adaptive())
    assert version_of(data) == 2
    assert decode(data) == adaptive()
    # a version 2 period chunk (another encoder's) means what the version 1 one means
    assert decode(forge(golden_chunk(), version=2)) == golden_chunk()


def test_the_mask_field_belongs_to_version_2_only():
    with rejects("EpisodeChunk.mask", "from format version 2 on (this message is version 1)"):
        decode(forge(golden_chunk(), version=1, add={"mask": "period"}))
    with rejects("EpisodeChunk.mask", "missing from the header"):
        decode(forge(adaptive(), version=2, drop=("mask",)))
    with rejects("EpisodeChunk.mask", "is not one of"):
        decode(forge(adaptive(), version=2, add={"mask": "random"}))
    with rejects("EpisodeChunk.mask", "is not one of"):
        encode(adaptive(mask="random"))
    with rejects("version", "reads format versions 1, 2 and 3 only"):
        decode(forge(golden_chunk(), version=4))
    # a version 1 header read as version 1 without mask: the period rule checks it
    assert decode(forge(golden_chunk(), version=1)).mask == "period"


def test_the_signer_keeps_the_version_of_what_it_signs():
    from selfdreamer.protocol import PolicyWeights, Signer, signing
    w = PolicyWeights(RUN, 1, "fp", "float16", 0, 0, {"x": np.ones((2, 2), np.float16)})
    signed = Signer(signing.generate_signing_key()).sign(encode(w))
    assert version_of(signed) == 1 and decode(signed) == w


# ---------------------------------------------------------------- the adaptive rule on the wire
def test_valid_adaptive_chunks_round_trip():
    for chunk in (adaptive(), adaptive(kept=range(12), max_gap=1), adaptive(kept=(12, 16), first=12, T=5),
                  adaptive(kept=(26, 29), first=26, T=4, episode_steps=30)):
        assert decode(encode(chunk), expect=EpisodeChunk) == chunk


HOSTILE = [
    ("not starting on the chunk's first step", dict(kept=(1, 4, 8)), "kept_index[0] is 1"),
    ("the episode's first step not kept", dict(kept=(2, 5, 9)), "a chunk starts on a kept step: first_step 0"),
    ("descending", dict(kept=(0, 4, 2, 6, 9)), "not ascending: kept_index[1] = 4, kept_index[2] = 2"),
    ("repeated", dict(kept=(0, 3, 3, 6, 9)), "not ascending"),
    ("outside the chunk", dict(kept=(0, 4, 8, 12)), "outside the chunk's steps [0, 12)"),
    ("negative", dict(kept=(0, -1)), "not ascending"),
    ("a gap above the max gap", dict(kept=(0, 3, 8, 11)),
     "a gap of 5 steps from step 3 to step 8 exceeds the max gap 4"),
    ("the last gap to the chunk's end", dict(kept=(0, 4, 7)), "a gap of 5 steps from step 7 to the chunk's end 12"),
    ("max gap 1 with a hole", dict(kept=(0, 1, 3), T=4, max_gap=1), "a gap of 2 steps"),
]


@pytest.mark.parametrize("what,change,problem", HOSTILE, ids=[h[0] for h in HOSTILE])
def test_a_hostile_adaptive_kept_index_is_refused_both_ways(what, change, problem):
    chunk = adaptive(**change)
    with rejects("EpisodeChunk.kept_index", problem):
        encode(chunk)
    with rejects("EpisodeChunk.kept_index", problem):
        decode(forge(chunk))


def test_an_adaptive_chunk_has_phase_0_and_the_period_check_stays_exact():
    with rejects("EpisodeChunk.phase", "with mask 'adaptive' (its phase is 0)"):
        encode(adaptive(phase=1))
    # kept steps the adaptive rule allows are not the period rule's: a period chunk stays exact
    period = dataclasses.replace(adaptive(kept=(0, 2, 4, 6, 8, 10), max_gap=2), mask="period")
    assert decode(encode(period)).mask == "period"
    with rejects("EpisodeChunk.kept_index", "but the kept steps of first_step 0, T 12, period 2"):
        encode(dataclasses.replace(adaptive(kept=(0, 1, 4, 6, 8, 10), max_gap=2), mask="period"))


# ---------------------------------------------------------------- the cloud's ingest
RULES = Rules(run_id=RUN, task="cheetah_run", image_size=8, max_bytes=1 << 20)


def test_ingest_refuses_a_hostile_adaptive_chunk_and_stores_a_good_one(tmp_path):
    store = ChunkStore(tmp_path)
    good = ingest_one(store, RULES, "e1", encode(adaptive()))
    assert good.status == "stored" and good.policy_steps == 11
    assert store.load(next(iter(store.entries()))).mask == "adaptive"
    for _, change, problem in HOSTILE:
        r = ingest_one(store, RULES, "e1", forge(adaptive(episode_id="e1-bad", **change)))
        assert r.status == "rejected" and r.reason.startswith("undecodable: EpisodeChunk.kept_index: "), r.reason
        assert problem in r.reason
    assert len(store) == 1


def test_the_ingest_service_answers_rejected_and_counts_it(tmp_path):
    net = FakeNetwork()
    cloud, edge = net.transport("cloud"), net.transport("edge")
    pool = WorkerPool(0, str(tmp_path), RULES, queue_size=8)
    svc = IngestService(cloud, RUN, pool, max_bytes=RULES.max_bytes)
    try:
        key = keys.ingest(RUN, "e1")
        [reply] = edge.get(key, forge(adaptive(kept=(0, 3, 8, 11))), timeout=30)
        ack = decode(reply.payload, expect=Ack)
        assert ack.status == "rejected" and "exceeds the max gap 4" in ack.reason
        [reply] = edge.get(key, encode(adaptive()), timeout=30)
        assert decode(reply.payload, expect=Ack).status == "stored"
        c = svc.counters()
        assert c["rejected"] == 1 and c["stored"] == 1 and svc.tally.reject_reasons["undecodable"] == 1
    finally:
        svc.close()
        pool.close()


def test_a_bad_mask_never_raises_anything_but_protocol_error():
    for data in (forge(adaptive(), add={"mask": 7}), forge(adaptive(), add={"mask": None}),
                 forge(adaptive(kept=(0,), T=1, max_gap=1)) + b"x"):
        with pytest.raises(ProtocolError):
            decode(data)


def test_the_readme_example_decodes_and_pads_an_adaptive_chunk():
    from test_protocol_readme import example_code
    namespace = {"__name__": "readme_example"}
    exec(compile(example_code(), "protocol/README.md", "exec"), namespace)
    original = adaptive(kept=(4, 5, 8, 11, 14), first=4, T=12)
    decoded = namespace["decode_episode_chunk"](encode(original))
    for field in EpisodeChunk.__dataclass_fields__:
        want, got = getattr(original, field), decoded[field]
        assert (np.array_equal(got, want) and got.dtype == want.dtype) if isinstance(want, np.ndarray) else got == want
    padded = namespace["padded_frames"](decoded)
    last = [max(k for k in original.kept_index if k <= 4 + t) for t in range(12)]
    assert np.array_equal(padded, original.frames[[list(original.kept_index).index(k) for k in last]])
    assert namespace["decode_episode_chunk"](GOLDEN_V1)["mask"] == "period"
