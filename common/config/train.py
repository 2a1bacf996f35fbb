"""The training schedule, shared by the single-process loop and the distributed cloud.

Counts follow the reference: `steps`, `prefill`, `eval_every` and `log_every` are env steps
(simulator steps); `train_every` is in policy steps (env steps / action_repeat).

`replay_capacity` is a string so that it can say "auto" (YAML and --set integers are read as
their digits): "auto" bounds the replay by the machine's memory (cloud/replay.py ReplayMemory),
"0" holds every step, any other integer is the bound in steps held. `parse_replay_capacity`
turns it into AUTO or an int."""
from dataclasses import dataclass

AUTO = "auto"
COMPILE_MODES = ("off", "scan", "step")
_COMPILE_ALIASES = {"true": "scan", "false": "off", "on": "scan", "yes": "scan", "no": "off"}


class CompileMode(str):
    """train.compile's type: one of COMPILE_MODES, with the old boolean setting (YAML true/false,
    "on"/"off") read as scan/off, so configs saved before the modes existed still load."""

    @staticmethod
    def coerce(value, key: str) -> str:
        from .errors import ConfigError
        text = str(value).strip().lower() if isinstance(value, (str, bool)) else None
        mode = _COMPILE_ALIASES.get(text, text)
        if mode not in COMPILE_MODES:
            raise ConfigError(f"{key}: {value!r} is not a choice (allowed: {', '.join(COMPILE_MODES)}; "
                              "true and false mean scan and off)")
        return mode


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 1_000_000
    prefill: int = 5000
    pretrain: int = 100
    train_every: int = 5               # one update every N policy steps
    train_steps: int = 1
    batch: int = 50
    length: int = 51
    eval_every: int = 10_000
    eval_eps: int = 10
    log_every: int = 10_000
    checkpoint_every: int = 1000       # updates
    precision: str = "32"              # "32" or "bf16": bf16 autocast of the networks (CUDA only)
    # off | scan (torch.compile of the RSSM scan and imagination loops) | step (each of the update's
    # two gradient computations compiled whole, forward + backward); true/false: scan/off
    compile: CompileMode = "off"
    cuda_graphs: bool = False          # CUDA: capture the update's gradient computations, replay them
    device: str = "cpu"
    seed: int = 0
    threads: int = 0                   # torch CPU threads; 0 = torch's default
    # steps held in memory per replay copy (oldest episodes dropped; disk keeps all): "auto" = what
    # fits in half the physical RAM (split over the batch workers), "0" = all, N = N steps
    replay_capacity: str = AUTO
    replay_compressed: bool = True     # keep frames as the wire's zstd bytes, decode them when sampling
    eval_seed: int = 1_000_000         # eval envs are seeded from this, the edge id and the eval (fresh episodes each time)
    # the most of a batch one edge's data may be, in expectation (cloud/replay.py): "auto" = twice an
    # equal share among the edges that sent data recently with transport.secure, else 1 (proportional)
    max_edge_share: str = AUTO
    eval_full: bool = False            # also play each eval's episodes with every frame kept (P=1): eval_return_full


def parse_replay_capacity(value) -> int | str:
    """AUTO, or the bound in steps (0 = unlimited). ValueError names what is accepted."""
    if isinstance(value, bool):
        raise ValueError(f"expected 'auto' or an integer >= 0, got {value!r}")
    if isinstance(value, int):
        steps = value
    elif isinstance(value, str) and value.strip().lower() == AUTO:
        return AUTO
    else:
        try:
            number = float(str(value).strip())          # "5000", YAML's 1e6, a saved 5000.0
        except ValueError:
            number = float("nan")
        if not number.is_integer():
            raise ValueError(f"expected 'auto' or an integer >= 0, got {value!r}")
        steps = int(number)
    if steps < 0:
        raise ValueError(f"expected 'auto' or an integer >= 0, got {value!r}")
    return steps
