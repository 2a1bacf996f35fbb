"""The edge's environment: which task (DMC, gym:ID, module.path:factory: tasks.py), how it is
rendered, and how frames are masked."""
import math
from dataclasses import dataclass


@dataclass(frozen=True)
class EnvConfig:
    task: str = "cheetah_run"          # DMC domain_task (cup_catch too), gym:ID, or module.path:factory
    image_size: int = 64
    action_repeat: int = 2             # rewards are summed over the repeats
    time_limit: int = 1000             # env steps per episode (500 policy steps at repeat 2)
    camera: int = -1                   # -1: the paper's choice (0, or 2 for quadruped); gym: the env's own
    mask_period: int = 2               # P: keep every P-th frame (1 = standard DMC)
    mask_phase: int = 0                # step i (0-based) is kept iff (i - phase) % P == 0
    render: str = "faithful"           # "faithful" (shadows, as in the paper) or "fast"
    natural_background: bool = False   # section 4 of the paper: video where blue dominates
    background_dir: str = ""           # training videos; empty = procedural moving background
    eval_background_dir: str = ""      # held-out videos for evaluation; empty = background_dir
    background_max_videos: int = 100   # DreamerPro: at most 100 videos of the folder (shuffled by seed)
    background_max_frames: int = 1000  # frames decoded per video (DreamerPro reads the first 1000)
    # [low, high]: the returns an episode can have; an eval result outside is refused (cloud/evaluation.py).
    # Empty = auto: DMC tasks [0, time_limit] (reward in [0, 1] per env step), other tasks unbounded
    return_bounds: tuple[float, ...] = ()


def return_bounds(env: EnvConfig) -> tuple[float, float]:
    """The (low, high) an episode's return can take: env.return_bounds, or the task's own (auto)."""
    if env.return_bounds:
        low, high = env.return_bounds
        return float(low), float(high)
    from .tasks import task_kind
    if task_kind(env.task) == "dmc":
        return 0.0, float(env.time_limit)
    return -math.inf, math.inf
