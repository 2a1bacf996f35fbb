"""Named presets, as partial config trees merged over the dataclass defaults.

- `paper`: the reference's DMC settings (DreamerPro, batch 50 x 51, 1M env steps). GPU work.
- `small`: a CPU preset that learns an easy task on a 2-core machine within about an hour.
- `debug`: tests; milliseconds per update.
"""

DEFAULT_PRESET = "small"       # every program's default: it runs on a laptop CPU

PRESETS: dict[str, dict] = {
    "paper": {},
    "small": {
        "model": {
            "encoder": {"depth": 16},
            "decoder": {"depth": 16},
            "rssm": {"deter": 100, "hidden": 100, "stoch": 16},
            "reward": {"layers": 2, "units": 200},
            "critic": {"layers": 2, "units": 200},
            "actor": {"layers": 2, "units": 200},
        },
        # ACT prototypes move ~lr/|c| rad per update: 1e-3 lets them settle within a ~5k-update run.
        # 20 entropy samples instead of 100 saves ~10% of a CPU update (the entropy bonus is 1e-4).
        # A CPU run makes a few thousand updates, not the reference's 1e5: learning rates 2x (model)
        # and ~4x (actor, critic) the reference's, as in Dreamer v1's model lr (6e-4).
        "agent": {"proto": {"num_prototypes": 256, "freeze_iters": 500},
                  "act": {"lr": 1e-3},
                  "behavior": {"entropy_samples": 20},
                  "optim": {"model_lr": 6e-4, "actor_lr": 3e-4, "critic_lr": 3e-4}},
        # About an hour on an idle 2-core CPU (~0.75 s per update at 16 x 32 with two views):
        # 1 update per 4 policy steps, the reference's prefill and pretrain; 5 eval episodes.
        "train": {"batch": 16, "length": 32, "steps": 40_000, "prefill": 5000, "pretrain": 100,
                  "train_every": 4, "eval_every": 5000, "eval_eps": 5, "log_every": 1000,
                  "checkpoint_every": 500},
    },
    "debug": {
        "model": {
            "encoder": {"depth": 4},
            "decoder": {"depth": 4},
            "rssm": {"deter": 16, "hidden": 16, "stoch": 4},
            "reward": {"layers": 1, "units": 16},
            "critic": {"layers": 1, "units": 16},
            "actor": {"layers": 1, "units": 16, "mode_samples": 4},
        },
        "agent": {"proto": {"num_prototypes": 8, "dim": 8, "freeze_iters": 2},
                  "act": {"num_prototypes": 4},
                  "behavior": {"horizon": 4, "slow_target_update": 2, "entropy_samples": 4}},
        "train": {"batch": 2, "length": 8, "steps": 2000, "prefill": 100, "pretrain": 1,
                  "eval_every": 1000, "eval_eps": 1, "log_every": 100, "checkpoint_every": 5},
        "env": {"time_limit": 100},
    },
}
