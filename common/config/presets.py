"""Named presets, as partial config trees merged over the dataclass defaults.

- `paper`: the reference's DMC settings (1M env steps, P=2 unless env.mask_period says otherwise).
  Its batch is per algorithm, as in the reference's three code bases (ALGO_PRESETS below):
  selfdreamer and dreamerpro 50 x 51 (the extra step is the prototype losses' warm-up), dreamer
  50 x 50, tpc 150 x 50 (TPC's negatives are the other sequences of the batch). GPU work.
- `small`: a CPU preset that learns an easy task on a 2-core machine within about an hour
  (16 x 32 for every algorithm).
- `debug`: tests; milliseconds per update.

A preset is the base layer; its per-algorithm layer for the run's `agent.algo` goes on top, then
the config file, typed values and `--set`, so an explicit `train.batch` always wins (load.py).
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

# Per-algorithm layers, merged over PRESETS[preset] for the run's agent.algo (missing: nothing).
# Reference (notes section 6): DreamerPro/dreamerv2/configs.yaml dataset {batch: 50, length: 51},
# Dreamer/ {batch: 50, length: 50}, TPC/ {batch: 150, length: 50} (run name tpc_batch_150).
ALGO_PRESETS: dict[str, dict[str, dict]] = {
    "paper": {
        "dreamer": {"train": {"batch": 50, "length": 50}},
        "tpc": {"train": {"batch": 150, "length": 50}},
    },
}

