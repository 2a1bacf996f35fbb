"""How long the learner's first update takes to compile, said before it starts.

With train.compile scan or step the first update traces and compiles the learner (torch.compile,
inductor): minutes on a CPU the first time, much less once inductor's cache (TORCHINDUCTOR_CACHE_DIR,
by default /tmp/torchinductor_$USER) holds the kernels. A loop calls `text()` before the first
update, shows it where it shows why the learner is not training ("compiling the learner (~95 s,
as last time)"), and `done(seconds)` after it; the time is kept, per compile mode, device and
learner shape, in `compile_times.json` in inductor's cache folder, for the next start's estimate.
"""
from __future__ import annotations

import getpass
import json
import os
import tempfile

FILE = "compile_times.json"


def cache_dir() -> str:
    """inductor's cache folder (where its own default puts it)."""
    explicit = os.environ.get("TORCHINDUCTOR_CACHE_DIR")
    if explicit:
        return explicit
    try:
        user = getpass.getuser()
    except (KeyError, OSError):
        user = str(os.getuid())
    return os.path.join(tempfile.gettempdir(), f"torchinductor_{user}")


class CompileClock:
    """`key`: what the compile time depends on (mode, device, algorithm, preset shapes)."""

    def __init__(self, mode: str, key: str, folder: str | None = None):
        self.mode, self.key = mode, f"{mode}|{key}"
        self.path = os.path.join(folder or cache_dir(), FILE)

    def _times(self) -> dict:
        try:
            with open(self.path) as fh:
                times = json.load(fh)
            return times if isinstance(times, dict) else {}
        except (OSError, ValueError):
            return {}

    def estimate(self) -> float | None:
        seconds = self._times().get(self.key)
        return float(seconds) if isinstance(seconds, (int, float)) and seconds > 0 else None

    def text(self) -> str:
        seconds = self.estimate()
        if seconds is None:
            return (f"compiling the learner (train.compile {self.mode}; the first time: minutes on a CPU, "
                    f"then cached)")
        return f"compiling the learner (~{seconds:.0f} s, as last time; train.compile {self.mode})"

    def done(self, seconds: float) -> None:
        """Keep the first update's time for the next estimate (best effort: a read-only cache is fine)."""
        times = self._times()
        times[self.key] = round(float(seconds), 1)
        try:
            os.makedirs(os.path.dirname(self.path), exist_ok=True)
            tmp = f"{self.path}.{os.getpid()}.tmp"
            with open(tmp, "w") as fh:
                json.dump(times, fh, indent=1, sort_keys=True)
            os.replace(tmp, self.path)
        except OSError:
            pass


def clock_for(learner) -> CompileClock | None:
    """The clock of a learner that compiles (None with train.compile off)."""
    if learner.compile_mode == "off":
        return None
    m = learner.model_cfg
    key = (f"{learner.device.type}|{learner.algo}|a{learner.action_dim}|img{m.encoder.image_size}|"
           f"deter{m.rssm.deter}|b{learner.train_cfg.batch}x{learner.train_cfg.length}|"
           f"{'graphs' if learner.cuda_graphs else 'nographs'}")
    return CompileClock(learner.compile_mode, key)
