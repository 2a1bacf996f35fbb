"""The final evaluation of a distributed run, from the cloud's last checkpoint.

    python -m selfdreamer.benchmarks.reproduce.final_eval CLOUD_LOGDIR OUT.json [--device cuda]

The same evaluation as the single-process loop's at that env step (deploy/single.py `evaluate`:
the policy's mode, train.eval_eps episodes of the eval env, seeded as that loop seeds it, acting
on a generator seeded from the same eval seed, the edge's own actor loop), on the learner the
cloud saved at the end of its budget. Writes
{"env_step", "updates", "eval_return", "eval_return_std", "eval_returns"}.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="final_eval", description=__doc__.split("\n\n")[0])
    p.add_argument("logdir")
    p.add_argument("out")
    p.add_argument("--device", default="cpu")
    args = p.parse_args(argv)

    from selfdreamer.cloud.learn import Learner
    from selfdreamer.cloud.checkpoint import load_run
    from selfdreamer.common.config import load_config
    from selfdreamer.deploy.single import EDGE_ID, LearnerWeights, eval_seed, evaluate

    cfg = load_config(file=os.path.join(args.logdir, "config.yaml"))
    loaded = load_run(args.logdir, map_location=args.device)
    if loaded is None:
        print(f"final_eval: {args.logdir} has no checkpoint", file=sys.stderr)
        return 1
    state, meta = loaded
    learner = Learner.of(cfg, int(meta["action_dim"]), args.device, cfg.train.seed)
    learner.load_state_dict(state["learner"])
    env_step = int(meta["env_steps"])
    # the episodes selfdreamer-train would evaluate at this env step
    returns = evaluate(cfg, LearnerWeights(learner, acting=True), cfg.train.eval_eps,
                       eval_seed(cfg, EDGE_ID, env_step))
    record = {"env_step": env_step, "updates": int(meta["updates"]),
              "eval_return": float(np.mean(returns)), "eval_return_std": float(np.std(returns)),
              "eval_returns": [float(r) for r in returns]}
    tmp = args.out + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(record, fh)
    os.replace(tmp, args.out)
    print(f"final_eval: env_step {record['env_step']}, return {record['eval_return']:.1f}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
