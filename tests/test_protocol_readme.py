"""protocol/README.md's example decoder, run against a real encoded chunk, so the doc cannot rot."""
import ast
import pathlib
import re
import subprocess
import sys

import numpy as np

from selfdreamer.protocol import EpisodeChunk, encode
from selfdreamer.protocol.masking import kept_steps

README = pathlib.Path(__file__).resolve().parents[1] / "protocol" / "README.md"
ALLOWED_IMPORTS = {"msgpack", "zstandard", "numpy", "struct", "zlib", "sys"}


def example_code() -> str:
    text = README.read_text()
    match = re.search(r"<!-- example:begin -->\s*```python\n(.*?)```\s*<!-- example:end -->", text, re.S)
    assert match, "README.md lost its example block"
    return match.group(1)


def chunk() -> EpisodeChunk:
    rng = np.random.default_rng(1)
    T, period, phase, first_step = 12, 3, 1, 4
    kept = kept_steps(first_step, T, period, phase)
    frames = np.repeat(rng.integers(0, 256, (1, 64, 64, 3), dtype=np.uint8), len(kept), axis=0)
    frames[:, 10:20, 10:20] = np.arange(len(kept), dtype=np.uint8)[:, None, None, None]
    return EpisodeChunk("run-1", "edge-1", "edge-1-0123456789ab", 1, 3, 7, "cheetah_run", period, phase,
                        first_step, 501, False, rng.uniform(-1, 1, (T, 6)).astype(np.float32),
                        rng.normal(size=T).astype(np.float32), np.ones(T, np.float32), kept, frames)


def test_example_uses_only_msgpack_zstandard_numpy_and_stdlib():
    tree = ast.parse(example_code())
    imported = {alias.name.split(".")[0] for node in ast.walk(tree) if isinstance(node, ast.Import)
                for alias in node.names}
    imported |= {node.module.split(".")[0] for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)}
    assert imported <= ALLOWED_IMPORTS, imported - ALLOWED_IMPORTS


def test_example_decodes_a_real_chunk_exactly():
    original = chunk()
    namespace = {"__name__": "readme_example"}
    exec(compile(example_code(), str(README), "exec"), namespace)
    decoded = namespace["decode_episode_chunk"](encode(original))
    for field in EpisodeChunk.__dataclass_fields__:
        want, got = getattr(original, field), decoded[field]
        if isinstance(want, np.ndarray):
            assert got.dtype == want.dtype and np.array_equal(got, want), field
        else:
            assert got == want, field
    padded = namespace["padded_frames"](decoded)
    steps = original.first_step + np.arange(len(original.rewards))
    for t, step in enumerate(steps):   # the frame of the last kept step at or before this step
        last_kept = max(k for k in original.kept_index if k <= step)
        assert np.array_equal(padded[t], original.frames[list(original.kept_index).index(last_kept)])


def test_example_runs_as_a_script(tmp_path):
    (tmp_path / "example.py").write_text(example_code())
    (tmp_path / "chunk.bin").write_bytes(encode(chunk()))
    out = subprocess.run([sys.executable, "-I", str(tmp_path / "example.py"), str(tmp_path / "chunk.bin")],
                         capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("edge-1-0123456789ab cheetah_run steps 4 + 12 kept 4 padded (12, 64, 64, 3)")
