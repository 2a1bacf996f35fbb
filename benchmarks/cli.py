"""`selfdreamer-bench NAME [args]`: dispatches to a benchmark module's `main(argv) -> int`.

Modules are imported only when chosen, so a benchmark's heavy imports (torch, rendering) never slow
the others. To add one, add `name: "selfdreamer.benchmarks.module"` to COMMANDS.
"""
from __future__ import annotations

import importlib
import sys

COMMANDS: dict[str, str] = {
    "bandwidth": "selfdreamer.benchmarks.bandwidth",       # uplink bytes: masking + codec vs PNG
    "render-fast": "selfdreamer.benchmarks.render_fast",   # fast renderer: speed and pixel difference
    "learner": "selfdreamer.benchmarks.learner_step",      # learner update time per algorithm, breakdown
    "learners": "selfdreamer.benchmarks.learners",         # N data-parallel learner ranks: updates/s, replay/s
    "gpu-check": "selfdreamer.benchmarks.gpu_check",       # the GPU path in one bounded run (gpu_check.sh)
    "learning-check": "selfdreamer.benchmarks.learning_check",  # single-process loop: eval return vs random
    "e2e": "selfdreamer.benchmarks.e2e",                   # distributed vs single-process throughput
    "ingest": "selfdreamer.benchmarks.ingest",             # cloud ingest capacity per --workers
    "flood": "selfdreamer.benchmarks.flood",               # one edge floods: the honest edge's acks, the flooder's share
    "load": "selfdreamer.benchmarks.load",                 # 32 simulated edges, one cloud, optionally a router mesh
    "weights": "selfdreamer.benchmarks.weights",           # weights bytes per publish, publish-to-swap latency
    "weights-fidelity": "selfdreamer.benchmarks.weights_fidelity",  # trained policy after float16/int8 vs float32
    "weights-delta": "selfdreamer.benchmarks.weights_delta",   # full vs delta bytes per publish, lag under the budget
    "link-budget": "selfdreamer.benchmarks.link_budget",   # uplink/downlink bytes per env step vs raw
    "link-live": "selfdreamer.benchmarks.link_live",       # the whole link measured on a running stack via relays
    "mask-cost": "selfdreamer.benchmarks.mask_cost",       # adaptive masking's render + judge cost vs P=2
    "startup": "selfdreamer.benchmarks.startup",             # the launcher: time to a live stack, Ctrl-C to exit
    "time-to-learn": "selfdreamer.benchmarks.time_to_learn",  # the main stack: minutes to the first eval return >= 100
    "reproduce": "selfdreamer.benchmarks.reproduce",         # the paper's Tables 1-4: runs, table.md, curves
    "replay-memory": "selfdreamer.benchmarks.replay_memory",  # replay RAM per 1M env steps, sampling vs learner
    "loss-scale": "selfdreamer.benchmarks.loss_scale",     # each loss term's gradient norm on encoder and RSSM at init
}


def usage() -> str:
    names = "\n".join(f"  {name:<14} {COMMANDS[name]}" for name in sorted(COMMANDS))
    return f"usage: selfdreamer-bench NAME [args]   (NAME --help for its options)\n\nbenchmarks:\n{names}"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(usage())
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"selfdreamer-bench: unknown benchmark {name!r}\n\n{usage()}", file=sys.stderr)
        return 2
    return int(importlib.import_module(COMMANDS[name]).main(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
