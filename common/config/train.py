"""The training schedule, shared by the single-process loop and the distributed cloud.

Counts follow the reference: `steps`, `prefill`, `eval_every` and `log_every` are env steps
(simulator steps); `train_every` is in policy steps (env steps / action_repeat)."""
from dataclasses import dataclass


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
    precision: str = "32"              # "32" or "bf16" (CUDA)
    compile: bool = False              # torch.compile on CUDA
    device: str = "cpu"
    seed: int = 0
    threads: int = 0                   # torch CPU threads; 0 = torch's default
    replay_capacity: int = 0           # steps held in memory (oldest episodes dropped; disk keeps all); 0 = all
    eval_seed: int = 1_000_000         # every eval: a fresh env seeded this, reset eval_eps times (same episodes)
