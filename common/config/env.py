"""The edge's environment: which task (DMC, gym:ID, module.path:factory: tasks.py), how it is
rendered, and how frames are masked."""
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
