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
    # Which rule keeps frames (protocol/masking.py): "period" (Algorithm 1, mask_period) or
    # "adaptive": a frame is kept when it differs enough from the last kept one (the judge's mean
    # absolute difference of 16x16 luma images, gray levels 0..255, >= mask_threshold), and at least
    # every mask_max_gap steps; step 0 always. README "Content-adaptive masking".
    mask: str = "period"
    mask_max_gap: int = 4              # adaptive: the most steps between two kept frames (the chunk's period)
    mask_threshold: float = 2.0        # adaptive: the difference that keeps a frame (with a budget: its start)
    mask_budget: str = "off"           # adaptive: uplink bytes per env step an episode may use (off: none)
    mask_judge: str = "auto"           # adaptive: "low" (a 16x16 render, DMC), "full" (every frame); auto
    render: str = "faithful"           # "faithful" (shadows, as in the paper) or "fast"
    natural_background: bool = False   # section 4 of the paper: video where blue dominates
    # Evaluation never sees a training background (DreamerPro evaluates on Kinetics' test videos):
    background_dir: str = ""           # the videos; empty = the procedural moving background (eval: its own seeds)
    eval_background_dir: str = ""      # held-out videos for evaluation; empty = the held-out part of background_dir
    # with background_dir and no eval_background_dir: this fraction of its videos (at least one, evenly
    # spaced in name order, edge/background.py split_videos) only evaluates; 0 = evaluate on the training videos
    background_test_fraction: float = 0.2
    background_max_videos: int = 100   # DreamerPro: at most 100 videos of the folder (shuffled by seed)
    background_max_frames: int = 1000  # frames decoded per video (DreamerPro reads the first 1000)
    # [low, high]: the returns an episode can have; an eval result outside is refused (cloud/evaluation.py).
    # Empty = auto: DMC tasks [0, time_limit] (reward in [0, 1] per env step), other tasks unbounded
    return_bounds: tuple[float, ...] = ()

    def __post_init__(self):
        f = self.background_test_fraction
        if isinstance(f, bool) or not isinstance(f, (int, float)) or not 0 <= f < 1:
            from .errors import ConfigError
            raise ConfigError(f"env.background_test_fraction: {f!r} (allowed: a number in [0, 1); 0 evaluates "
                              "on the training videos)")


MASK_JUDGES = ("auto", "low", "full")


def parse_mask_budget(value) -> float | None:
    """env.mask_budget as bytes per env step (None: off); ValueError naming what is wrong."""
    text = str(value).strip().lower()
    if text in ("off", ""):
        return None
    try:
        budget = float(text)
    except ValueError:
        raise ValueError(f"{value!r} is not a number of bytes per env step") from None
    if not math.isfinite(budget) or budget <= 0:
        raise ValueError(f"must be > 0 bytes per env step, got {value!r}")
    return budget


def mask_judge(env: EnvConfig) -> str:
    """env.mask_judge resolved: auto is "low" for a DMC task (it can render small), else "full"."""
    if env.mask_judge != "auto":
        return env.mask_judge
    from .tasks import task_kind
    return "low" if task_kind(env.task) == "dmc" else "full"


def return_bounds(env: EnvConfig) -> tuple[float, float]:
    """The (low, high) an episode's return can take: env.return_bounds, or the task's own (auto)."""
    if env.return_bounds:
        low, high = env.return_bounds
        return float(low), float(high)
    from .tasks import task_kind
    if task_kind(env.task) == "dmc":
        return 0.0, float(env.time_limit)
    return -math.inf, math.inf
