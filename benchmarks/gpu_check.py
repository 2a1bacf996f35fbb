"""`selfdreamer-bench gpu-check`: the GPU path checked in one bounded run (benchmarks/gpu_check.sh).

    python -m selfdreamer.benchmarks.gpu_check [--smoke] [--device auto|cuda|cpu] [--out DIR]
        [--budget-s 450] [--e2e-s 180] [--edges 8] [--render faithful|fast]
        [--modes off off+graphs step+graphs step] [--compile-algos selfdreamer] [--no-costs]

The learner's cells are (algorithm, precision, mode), a mode being train.compile with "+graphs" for
train.cuda_graphs true: off (eager), off+graphs (eager, captured in CUDA graphs), scan, step
(compiled whole), step+graphs (compiled whole and captured). In this order, each step bounded so
that the whole run ends within --budget-s:
1. the learner cells that compile nothing, on synthetic batches (learner_step.py), --warmup +
   --steps updates each: mode off for every algorithm (selfdreamer, dreamerpro, dreamer, tpc) at the
   preset (paper) in float32 and bf16 autocast, in one process (bounded by --learner-s and by what
   the stack is kept; a cell it does not finish FAILs); then off+graphs for --compile-algos (default
   selfdreamer), bf16 then float32, in one process (bounded by --graphs-s and what is left; at least
   4 warm-up updates, so that every timed update replays the captured graph; a cell it does not
   finish is a SKIP). A cell PASSes when every update ran and every loss is finite.
2. the stack: a render probe (ms per policy step of the edge's env in both renderers, and which GL
   renderer EGL gave), then `selfdreamer-cloud --device D` with --edges real edges (real rendering,
   env.render=--render) for --e2e-s seconds from when every edge has logged its start line (bounded
   by --startup-s); its metrics.jsonl gives the update time, the updates/s and the env steps/s, and
   the last update's losses must be finite.
3. the compiled cells, in the budget left, in the order of --modes (default step+graphs, then step),
   bf16 before float32, one process per cell (a first update compiles for minutes): a cell the
   budget cannot hold, or whose compilation outlasts what is left, is a SKIP with the reason.
4. hours per 1M env steps at the preset's train ratio: updates needed (1M / action_repeat x
   cloud.train_ratio) / the learner's updates/s, and 1M / the edges' env steps/s; the run takes the
   larger of the two. Each learner cell's h/1M is the updates needed x its median step.
Off CUDA, every +graphs cell is a SKIP with the reason (train.cuda_graphs is CUDA-only). Per cell:
ms/update, first-update seconds (with compile: the compilation), h/1M, ops per update, GPU kernels
per update, MFU and peak memory where learner_step measures them (--no-costs: not ops, kernels and
MFU). The fastest finished cell of the first --compile-algos algorithm gives the recommended
settings (on CUDA: the preset's CUDA default) and its h/1M goes in the summary line.
Prints one PASS/FAIL/SKIP line per check as it ends, then the tables; writes gpu_check.json (and the
cloud's metrics.jsonl and logs) to --out. Exit status 1 if any check failed, 2 for bad arguments.
--smoke (also the default without CUDA): the same steps on the CPU with the debug preset, tiny
budgets and 2 edges for about 20 s, so that the script keeps working where no GPU is.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time

from selfdreamer.benchmarks.children import Children, sets

os.environ.setdefault("MUJOCO_GL", "egl")

ALGOS = ("selfdreamer", "dreamerpro", "dreamer", "tpc")
PRECISIONS = ("32", "bf16")
RUN_ID = "gpu-check"
MILLION = 1_000_000

# what the full run on a GPU and the CPU smoke run use unless a flag says otherwise
PROFILES = {
    "full": {"preset": "paper", "precisions": ["32", "bf16"], "budget_s": 450.0, "e2e_s": 180.0, "edges": 8, "warmup": 3, "steps": 10,
             "startup_s": 150.0, "learner_s": 150.0, "graphs_s": 60.0, "min_compile_s": 75.0,
             "compile_cap_s": 1e9, "workers": 4, "stack_overhead_s": 90.0, "costs": True},
    # the smoke run gives its one compile cell 15 s: on a CPU that never finishes (the debug preset's
    # compilation takes minutes), so it checks the bounded, killed compile process and its SKIP line
    "smoke": {"preset": "debug", "precisions": ["32"], "budget_s": 120.0, "e2e_s": 20.0, "edges": 2, "warmup": 1, "steps": 1,
              "startup_s": 90.0, "learner_s": 60.0, "graphs_s": 30.0, "min_compile_s": 10.0,
              "compile_cap_s": 15.0, "workers": 1, "stack_overhead_s": 40.0, "costs": True},
}
STOP_S = 45.0         # SIGTERM to exit: edges, then the cloud's final checkpoint
SUMMARY_S = 5.0       # kept for the tables at the end


class Budget:
    def __init__(self, total_s: float):
        self.t0, self.total = time.monotonic(), total_s

    def used(self) -> float:
        return time.monotonic() - self.t0

    def left(self) -> float:
        return self.total - self.used()


class Checks:
    """PASS / FAIL / SKIP lines, printed as each check ends, and kept for the JSON."""

    def __init__(self):
        self.rows: list[dict] = []

    def add(self, status: str, name: str, detail: str) -> None:
        self.rows.append({"status": status, "name": name, "detail": detail})
        print(f"{status} {name}: {detail}", flush=True)

    def count(self, status: str) -> int:
        return sum(r["status"] == status for r in self.rows)


# ---------------------------------------------------------------------------------------- environment
def environment() -> dict:
    """What this machine has: Python, torch and CUDA, CPUs, the packages the stack imports."""
    import platform
    import torch
    env = {"python": sys.executable, "python_version": platform.python_version(), "torch": torch.__version__,
           "torch_cuda": torch.version.cuda, "cuda_available": torch.cuda.is_available(),
           "cpus": os.cpu_count(), "affinity_cpus": len(os.sched_getaffinity(0)),
           "mujoco_gl": os.environ.get("MUJOCO_GL"), "selfdreamer": os.path.dirname(os.path.dirname(__file__)),
           # what "float32" means on CUDA: matmuls at this precision, convolutions in TF32 if cuDNN allows it
           "float32_matmul_precision": torch.get_float32_matmul_precision(),
           "cudnn_allow_tf32": bool(torch.backends.cudnn.allow_tf32)}
    if env["cuda_available"]:
        p = torch.cuda.get_device_properties(0)
        env.update(cuda_devices=torch.cuda.device_count(), device_name=p.name,
                   capability=f"{p.major}.{p.minor}", device_mem_gib=round(p.total_memory / 2**30, 1),
                   bf16_supported=torch.cuda.is_bf16_supported())
    packages = {}
    for name in ("numpy", "mujoco", "dm_control", "zenoh", "zstandard", "cryptography", "tensorboardX", "OpenGL"):
        try:
            module = __import__(name)
            packages[name] = str(getattr(module, "__version__", "present"))
        except Exception as exc:       # missing, or a broken binary: the step that needs it says so
            packages[name] = f"MISSING ({type(exc).__name__}: {str(exc)[:80]})"
    env["packages"] = packages
    return env


def print_environment(env: dict) -> None:
    gpu = (f"CUDA device {env['device_name']} (capability {env['capability']}, {env['device_mem_gib']} GiB, "
           f"{env['cuda_devices']} visible, bf16 {'yes' if env['bf16_supported'] else 'NO'})"
           if env["cuda_available"] else "no CUDA device")
    print(f"gpu-check: torch {env['torch']} (CUDA build {env['torch_cuda']}), {gpu}, {env['cpus']} CPUs "
          f"({env['affinity_cpus']} usable), Python {env['python_version']} at {env['python']}", flush=True)
    print("gpu-check: packages " + ", ".join(f"{k} {v}" for k, v in env["packages"].items())
          + f"; MUJOCO_GL={env['mujoco_gl']}; code from {env['selfdreamer']}", flush=True)


# ---------------------------------------------------------------------------------------- processes
# Every process of the check leads its own process group; a stop is one SIGTERM (it stops its own
# workers in order), then SIGKILL to the whole group (compile workers, batch workers: nothing stays).
CHILDREN = Children()


def _started(log_path: str) -> bool:
    """Whether an edge got as far as its start line (and so its signal handlers)."""
    try:
        with open(log_path, errors="replace") as fh:
            return re.search(r"edge \S+: task \S+, P=", fh.read()) is not None    # edge/process.py's start line
    except OSError:
        return False


def run_bounded(cmd: list[str], log_path: str, timeout_s: float) -> tuple[int | None, bool]:
    """(exit status, timed out) of cmd, killed with its group after timeout_s."""
    proc = CHILDREN.start(cmd, log_path)
    try:
        return CHILDREN.wait(proc, max(1.0, timeout_s)), False
    except subprocess.TimeoutExpired:
        CHILDREN.stop(proc, 5.0)
        return None, True


def tail(path: str, lines: int = 12) -> str:
    try:
        with open(path, errors="replace") as fh:
            return "".join(fh.readlines()[-lines:]).rstrip()
    except OSError:
        return ""


def last_line(path: str) -> str:
    lines = [ln for ln in tail(path, 40).splitlines() if ln.strip()]
    errors = [ln for ln in lines if "Error" in ln or "error" in ln]
    return (errors or lines or ["(no output)"])[-1].strip()[:300]


# ---------------------------------------------------------------------------------------- 1, 3: learner
# The learner's modes: name -> (train.compile, train.cuda_graphs). `off` runs for every --algos, the
# others for --compile-algos; the uncompiled ones before the stack (seconds each), the compiled ones
# after it in the budget left (their first update compiles for minutes).
MODES = {"off": ("off", False), "off+graphs": ("off", True), "scan": ("scan", False),
         "step": ("step", False), "step+graphs": ("step", True)}
DEFAULT_MODES = ["off", "off+graphs", "step+graphs", "step"]   # the compiled ones run in this order
GRAPH_WARMUP = 4      # cloud/learn/step.py WARMUP eager calls + the capture: every timed update a replay


def compiled(mode: str) -> bool:
    return MODES[mode][0] != "off"


def graphs(mode: str) -> bool:
    return MODES[mode][1]


def precision_name(precision: str) -> str:
    return "bf16" if precision == "bf16" else "float32"


def cell_name(algo: str, precision: str, mode: str) -> str:
    return f"learner {algo} {precision_name(precision)} mode={mode}"


def mode_algos(args) -> list[str]:
    """The algorithms with cells in the modes other than off (--compile-algos)."""
    return list(ALGOS) if "all" in args.compile_algos else [a for a in ALGOS if a in args.compile_algos]


def precision_order(args) -> list[str]:
    return sorted(args.precisions, key=lambda p: p != "bf16")      # bf16 first: what a GPU run would use


def learner_cmd(args, algos, precisions, mode: str, json_path: str) -> list[str]:
    compile_, cuda_graphs = MODES[mode]
    warmup = max(args.warmup, GRAPH_WARMUP) if cuda_graphs else args.warmup
    cmd = [sys.executable, "-m", "selfdreamer.benchmarks.learner_step", "--preset", args.preset,
           "--device", args.device, "--algos", *algos, "--precision", *precisions, "--compile", compile_,
           "--cuda-graphs", "on" if cuda_graphs else "off", "--warmup", str(warmup), "--steps", str(args.steps),
           "--no-sections", "--no-overhead", "--json", json_path]
    if not args.costs:
        cmd.append("--no-costs")
    if args.inject_nan:
        cmd += ["--inject-nan", *args.inject_nan]
    if args.learner_set:
        cmd += ["--set", *args.learner_set]
    return cmd


def _skipped_cell(algo: str, precision: str, mode: str, status: str, why: str) -> dict:
    return {"algo": algo, "precision": precision, "mode": mode, "compile": compiled(mode),
            "compile_mode": MODES[mode][0], "cuda_graphs": graphs(mode), "status": status, "error": why,
            "step_ms": None, "h_per_1m": None, "first_update_s": None, "peak_mem_mib": None, "updates": 0}


def _pass_detail(cell: dict) -> str:
    parts = [f"{cell['step_ms']:.1f} ms/update (median of {len(cell['step_ms_all'])})",
             f"{cell['h_per_1m']:.2f} h per 1M env steps", f"first update {cell['first_update_s']:.2f} s"]
    if cell.get("ops") is not None:
        parts.append(f"{cell['ops']} ops/update" + (f" ({cell['compiled_kernels']} compiled kernels)"
                                                    if cell.get("compiled_kernels") else ""))
    if cell.get("gpu_kernels") is not None:
        parts.append(f"{cell['gpu_kernels']} GPU kernels/update")
    if cell.get("mfu") is not None:
        parts.append(f"MFU {100 * cell['mfu']:.0f}% ({cell['gflops']:.3g} of {cell['peak_gflops']:.3g} GFLOP/s)")
    if cell.get("graph_breaks") is not None and compiled(cell["mode"]):
        parts.append(f"{cell['graph_breaks']} graph breaks")
    if cell.get("peak_mem_mib"):
        parts.append(f"peak {cell['peak_mem_mib']:.0f} MiB")
    parts.append(f"autocast {cell.get('autocast')}, {len(cell['losses'])} losses finite after "
                 f"{cell['updates']} updates")
    return ", ".join(parts)


def run_learner(args, work: str, algos, precisions, mode: str, timeout_s: float, tag: str, checks: Checks,
                needed: float, timeout_status: str = "FAIL") -> list[dict]:
    """learner_step.py in one bounded process, every cell of algos x precisions in `mode`; one
    check per expected cell (missing ones say why)."""
    json_path, log_path = os.path.join(work, f"learner-{tag}.json"), os.path.join(work, f"learner-{tag}.log")
    t0 = time.monotonic()
    rc, timed_out = run_bounded(learner_cmd(args, algos, precisions, mode, json_path), log_path, timeout_s)
    wall = time.monotonic() - t0
    try:
        with open(json_path) as fh:
            got = {(c["algo"], c["precision"]): c for c in json.load(fh)["cells"]}
    except (OSError, ValueError, KeyError):
        got = {}
    work_done = ("compilation + updates" if compiled(mode) else "capture + updates" if graphs(mode) else "updates")
    cells = []
    for precision in precisions:
        for algo in algos:
            name = cell_name(algo, precision, mode)
            cell = got.get((algo, precision))
            if cell is None:
                why = (f"{work_done} not finished within its {timeout_s:.0f} s bound" if timed_out else
                       f"the learner process exited {rc} after {wall:.0f} s: {last_line(log_path)}")
                cell = _skipped_cell(algo, precision, mode,
                                     "SKIP" if timed_out and timeout_status == "SKIP" else "FAIL", why)
                checks.add(cell["status"], name, why)
            else:
                cell["mode"] = mode
                cell["h_per_1m"] = needed * cell["step_ms"] / 1000 / 3600 if cell.get("step_ms") else None
                if cell["status"] == "ok":
                    checks.add("PASS", name, _pass_detail(cell))
                else:
                    checks.add("FAIL", name, cell["error"])
            cells.append(cell)
    return cells


def skip_unplanned(args, checks: Checks) -> None:
    """SKIP lines for the cells no process runs: precisions left out, algorithms not in --compile-algos."""
    modes = [m for m in args.modes if m != "off"]
    for p in (p for p in PRECISIONS if p not in args.precisions):
        why = ("not in --precisions: bf16 autocast is CUDA-only in the Learner (cloud/learn/learner.py), so on "
               f"{args.device} a bf16 cell would time float32 again" if not args.device.startswith("cuda")
               else "not in --precisions")
        for algo in (args.algos if "off" in args.modes else []):
            checks.add("SKIP", cell_name(algo, p, "off"), why)
        for mode in modes:
            for algo in mode_algos(args):
                checks.add("SKIP", cell_name(algo, p, mode), why)
    others = [a for a in ALGOS if a not in mode_algos(args)]
    for mode in modes if others else []:
        checks.add("SKIP", f"learner {' '.join(others)} mode={mode}",
                   f"not in --compile-algos ({' '.join(args.compile_algos) or 'none'}): --compile-algos all "
                   "runs every algorithm in every mode (a compiled cell compiles for minutes)")


def no_cuda_graphs(args, checks: Checks) -> list[dict]:
    """Off CUDA, every CUDA-graph cell is a SKIP with the reason (no process runs)."""
    cells = []
    why = f"CUDA graphs need a CUDA device (train.cuda_graphs is CUDA-only; this run is on {args.device})"
    for mode in (m for m in args.modes if graphs(m)):
        for precision in precision_order(args):
            for algo in mode_algos(args):
                checks.add("SKIP", cell_name(algo, precision, mode), why)
                cells.append(_skipped_cell(algo, precision, mode, "SKIP", why))
    return cells


def run_uncompiled(args, work: str, budget: Budget, checks: Checks, reserve_s: float, needed: float) -> list[dict]:
    """Before the stack (reserve_s kept for it): `off` for every --algos in one process (a cell it
    does not finish FAILs), then `off+graphs` for --compile-algos in another (CUDA; in what the
    first left, a cell it does not finish is a SKIP)."""
    cells = []
    if "off" in args.modes and args.algos:
        bound = min(args.learner_s, max(10.0, budget.left() - reserve_s - SUMMARY_S))
        cells += run_learner(args, work, args.algos, args.precisions, "off", bound, "eager", checks, needed)
    if args.device.startswith("cuda") and "off+graphs" in args.modes and mode_algos(args):
        bound = min(args.graphs_s, max(10.0, budget.left() - reserve_s - SUMMARY_S))
        cells += run_learner(args, work, mode_algos(args), precision_order(args), "off+graphs", bound,
                             "off-graphs", checks, needed, timeout_status="SKIP")
    return cells


def compile_plan(args) -> list[tuple[str, str, str]]:
    """(mode, precision, algo) of the compiled cells, in the order they run: the modes as --modes
    lists them (default step+graphs, then step), bf16 before float32, algorithms in ALGOS order."""
    cuda = args.device.startswith("cuda")
    return [(m, p, a) for m in args.modes if compiled(m) and (cuda or not graphs(m))
            for p in precision_order(args) for a in mode_algos(args)]


def run_compile_cells(args, work: str, budget: Budget, checks: Checks, needed: float) -> list[dict]:
    """One bounded process per compiled cell, in the budget left: a cell that does not fit, or
    whose compilation outlasts what is left, is a SKIP with the reason."""
    cells, exhausted = [], None
    for mode, precision, algo in compile_plan(args):
        left = budget.left() - SUMMARY_S
        if exhausted is None and left < args.min_compile_s:
            exhausted = (f"time budget exhausted: {max(0.0, left):.0f} s left of --budget-s {budget.total:.0f}, "
                         f"a compiled cell is given at least {args.min_compile_s:.0f} s")
        if exhausted:
            checks.add("SKIP", cell_name(algo, precision, mode), exhausted)
            cells.append(_skipped_cell(algo, precision, mode, "SKIP", exhausted))
            continue
        got = run_learner(args, work, [algo], [precision], mode, min(left, args.compile_cap_s),
                          f"{mode.replace('+', '-')}-{algo}-{precision}", checks, needed, timeout_status="SKIP")
        cells += got
        if got and got[0]["status"] == "SKIP" and left <= args.compile_cap_s:
            exhausted = (f"time budget exhausted by the compiled cell before it ({algo} "
                         f"{precision_name(precision)} mode={mode})")
    return cells


def fastest(args, cells: list[dict]) -> dict | None:
    """The fastest finished cell of the first --compile-algos algorithm (else of the first --algos):
    its mode and precision as the settings to recommend, what it was compared with, what did not finish."""
    algos = mode_algos(args) or list(args.algos)
    if not algos:
        return None
    algo = algos[0]
    mine = [c for c in cells if c["algo"] == algo]
    done = sorted((c for c in mine if c["status"] == "ok" and c.get("step_ms")), key=lambda c: c["step_ms"])
    if not done:
        return {"algo": algo, "mode": None, "not_measured": [f"{c['mode']} {precision_name(c['precision'])}"
                                                            for c in mine]}
    best = done[0]
    compile_, cuda_graphs = MODES[best["mode"]]
    return {"algo": algo, "mode": best["mode"], "precision": best["precision"], "step_ms": best["step_ms"],
            "h_per_1m": best["h_per_1m"],
            "settings": [f"train.compile={compile_}", f"train.cuda_graphs={'true' if cuda_graphs else 'false'}",
                         f"train.precision={best['precision']}"],
            "compared": [f"{c['mode']} {precision_name(c['precision'])} {c['step_ms']:.1f} ms" for c in done],
            "not_measured": [f"{c['mode']} {precision_name(c['precision'])} ({c['status']})"
                             for c in mine if c not in done]}


def print_fastest(args, best: dict | None) -> None:
    if best is None:
        return
    if best["mode"] is None:
        print(f"\nFastest {best['algo']} cell: none finished ({', '.join(best['not_measured']) or 'none ran'})")
        return
    print(f"\nFastest {best['algo']} cell: {precision_name(best['precision'])} mode={best['mode']}, "
          f"{best['step_ms']:.1f} ms/update = {best['h_per_1m']:.2f} h per 1M env steps (the learner alone); "
          f"compared: {', '.join(best['compared'])}"
          + (f"; not finished: {', '.join(best['not_measured'])}" if best["not_measured"] else ""))
    where = (f"CUDA default for the {args.preset} preset" if args.device.startswith("cuda") else
             f"setting on {args.device} at the {args.preset} preset (a CPU run: not the CUDA recommendation)")
    print(f"Recommended {where}: {' '.join(best['settings'])}")


# ---------------------------------------------------------------------------------------- 2: the stack
def render_probe(args, work: str, checks: Checks) -> dict | None:
    log_path = os.path.join(work, "render-probe.log")
    rc, timed_out = run_bounded([sys.executable, "-m", "selfdreamer.benchmarks.render_probe", args.preset,
                                 str(args.probe_steps), *args.set],
                                log_path, 90.0)
    lines = [ln for ln in tail(log_path, 200).splitlines() if ln.startswith("PROBE ")]
    if rc != 0 or not lines:
        why = "did not finish in 90 s" if timed_out else f"exited {rc}: {last_line(log_path)}"
        checks.add("FAIL", "render probe", f"the edge's env could not render (MUJOCO_GL="
                   f"{os.environ.get('MUJOCO_GL')}): {why}")
        return None
    probe = json.loads(lines[-1][len("PROBE "):])
    checks.add("PASS", "render probe", "; ".join(
        f"{m} {r['ms_per_policy_step']:.1f} ms/policy step ({r['renders']} renders in {r['steps']} steps)"
        for m, r in probe.items()) + f"; GL renderer {probe['faithful']['gl_renderer']}")
    return probe


def run_stack(args, work: str, budget: Budget) -> dict:
    """The cloud and --edges edges for --e2e-s seconds (less if a slow start left less of the
    budget); the raw facts (records, summaries, exits)."""
    from selfdreamer.deploy.relay import free_port
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    common = ["--preset", args.preset, "--run-id", RUN_ID, *sets([f"env.render={args.render}", *args.set])]
    logdir = os.path.join(work, "cloud")
    cloud_log = os.path.join(work, "cloud.log")
    cloud = CHILDREN.start([sys.executable, "-m", "selfdreamer.cloud.cli", "--device", args.device, "--workers",
                            str(args.workers), "--listen", endpoint, "--logdir", logdir, "--new-run",
                            "--deadline", str(args.e2e_s + 2 * args.startup_s + 120), *common,
                            "--set", "train.eval_every=1000000000", *sets(args.cloud_set)], cloud_log)
    edges: list[subprocess.Popen] = []
    facts = {"endpoint": endpoint, "logdir": logdir, "edges": args.edges, "render": args.render,
             "device": args.device, "workers": args.workers}
    try:
        t0 = time.monotonic()
        while "cloud serving run" not in tail(cloud_log, 400):
            if cloud.poll() is not None or time.monotonic() - t0 > args.startup_s:
                why = (f"exited {cloud.returncode}" if cloud.poll() is not None
                       else f"not serving after {args.startup_s:.0f} s")
                facts["error"] = f"the cloud did not start ({why}): {last_line(cloud_log)}"
                return facts
            time.sleep(0.2)
        facts["cloud_start_s"] = time.monotonic() - t0
        for i in range(1, args.edges + 1):
            edges.append(CHILDREN.start([sys.executable, "-m", "selfdreamer.edge.cli", "--server", endpoint,
                                         "--edge-id", f"gpu-edge-{i}", "--seed", str(i),
                                         "--outbox", os.path.join(work, f"outbox-{i}"),
                                         "--summary", os.path.join(work, f"edge-{i}.json"),
                                         "--deadline", str(args.e2e_s + args.startup_s + 120), *common],
                                        os.path.join(work, f"edge-{i}.log")))
        t1 = time.monotonic()
        facts["error"] = _wait_for_edges(edges, work, cloud, cloud_log, args.startup_s)
        if facts["error"]:
            return facts
        facts["edges_start_s"] = time.monotonic() - t1
        facts["t_start"] = time.time()           # the window: every edge is up (imports and env built)
        run_s = max(10.0, min(args.e2e_s, budget.left() - STOP_S - 15 - SUMMARY_S))    # 10 s at least
        if run_s < args.e2e_s:
            print(f"  ... the edges run {run_s:.0f} s, not {args.e2e_s:.0f} s: the budget has no more left",
                  flush=True)
        facts["e2e_s_run"] = run_s
        end, next_note = time.monotonic() + run_s, time.monotonic() + 30
        while time.monotonic() < end:
            dead = [i + 1 for i, e in enumerate(edges) if e.poll() is not None]
            if cloud.poll() is not None or dead:
                facts["error"] = (f"the cloud exited {cloud.returncode} during the run: {last_line(cloud_log)}"
                                  if cloud.poll() is not None else
                                  f"edge {dead[0]} exited {edges[dead[0] - 1].returncode} during the run: "
                                  f"{last_line(os.path.join(work, f'edge-{dead[0]}.log'))}")
                break
            if time.monotonic() >= next_note:
                rec = stats_records(logdir)[-1:] or [{}]
                print(f"  ... {time.monotonic() - end + run_s:.0f}/{run_s:.0f} s: env step "
                      f"{rec[0].get('env_step')}, updates {rec[0].get('updates')}, policy v"
                      f"{rec[0].get('policy_version')}", flush=True)
                next_note += 30
            time.sleep(0.5)
        facts["t_stop"] = time.time()
    finally:
        facts["edge_exits"] = CHILDREN.stop_all(edges, STOP_S / 3)     # all at once: summaries, then exits
        facts["edge_started"] = [_started(os.path.join(work, f"edge-{i}.log")) for i in range(1, len(edges) + 1)]
        facts["cloud_exit"] = CHILDREN.stop(cloud, STOP_S)
    facts["records"] = stats_records(logdir)
    facts["edge_summaries"] = []
    for i in range(1, len(edges) + 1):
        try:
            with open(os.path.join(work, f"edge-{i}.json")) as fh:
                facts["edge_summaries"].append(json.load(fh))
        except (OSError, ValueError):
            facts["edge_summaries"].append(None)
    return facts


def _wait_for_edges(edges: list, work: str, cloud, cloud_log: str, timeout_s: float) -> str | None:
    """Until every edge has logged its start line (its imports done, its env built): None, else
    what went wrong (an edge or the cloud exited, or timeout_s passed)."""
    end = time.monotonic() + timeout_s
    waiting = list(range(1, len(edges) + 1))
    while waiting:
        waiting = [i for i in waiting if not _started(os.path.join(work, f"edge-{i}.log"))]
        dead = [i for i in waiting if edges[i - 1].poll() is not None]
        if dead:
            return (f"edge {dead[0]} exited {edges[dead[0] - 1].returncode} before it started: "
                    f"{last_line(os.path.join(work, f'edge-{dead[0]}.log'))}")
        if cloud.poll() is not None:
            return f"the cloud exited {cloud.returncode} while the edges started: {last_line(cloud_log)}"
        if waiting and time.monotonic() > end:
            return f"edges {waiting} not started after {timeout_s:.0f} s (no start line in their logs)"
        if waiting:
            time.sleep(0.2)
    return None


def stats_records(logdir: str) -> list[dict]:
    path = os.path.join(logdir, "metrics.jsonl")
    if not os.path.exists(path):
        return []
    from selfdreamer.common.metrics import read_metrics
    return [r for r in read_metrics(path) if r.get("kind") == "stats"]


def analyse_stack(facts: dict, ratio: float, action_repeat: int, pretrain: int) -> dict:
    """The learner's update time and updates/s, the edges' env steps/s, and what failed, from the
    run's facts (pure: tests feed it records)."""
    t_start, t_stop = facts.get("t_start", 0), facts.get("t_stop", math.inf)
    recs = [r for r in facts.get("records", []) if t_start - 5 <= r.get("time", 0) <= t_stop + 1]
    out = {"errors": [facts["error"]] if facts.get("error") else []}
    if facts.get("cloud_exit") not in (0, None) and not out["errors"]:
        out["errors"].append(f"the cloud exited {facts['cloud_exit']} after SIGTERM (0 expected)")
    # an edge still importing when the run ended dies of the SIGTERM before its handler exists
    started = facts.get("edge_started") or [True] * len(facts.get("edge_exits", []))
    bad_edges = [i + 1 for i, rc in enumerate(facts.get("edge_exits", []))
                 if rc not in (0, 1) and not (rc == -signal.SIGTERM and not started[i])]
    if bad_edges:
        out["errors"].append(f"edges {bad_edges} exited {[facts['edge_exits'][i - 1] for i in bad_edges]}")
    if not recs:
        out["errors"].append("no stats records in metrics.jsonl during the run")
        return out
    last = recs[-1]
    out.update(updates=int(last.get("updates", 0)), env_step=int(last.get("env_step", 0)),
               policy_version=int(last.get("policy_version", 0)), edges_live=last.get("edges"),
               pretrain=pretrain, pretrain_done=last.get("updates", 0) >= pretrain,
               sampler_wait_s=last.get("sampler_wait_s"), limiter_wait_s=last.get("limiter_wait_s"),
               limiter_lag=last.get("limiter_lag"))
    trained = [r for r in recs if r.get("updates", 0) >= 1]
    if not trained:
        out["errors"].append(f"the learner made no update (env steps received {last.get('env_step')})")
    else:
        a, b = trained[0], trained[-1]
        du = b["updates"] - a["updates"]
        if du >= 2:                      # a window that leaves out the first update's lazy set-up
            busy = (b["update_s"] - a["update_s"]) + (b["sampler_wait_s"] - a["sampler_wait_s"])
            out.update(window_updates=du, s_per_update=(b["update_s"] - a["update_s"]) / du,
                       learner_updates_per_s=du / busy if busy > 0 else None,
                       achieved_updates_per_s=du / max(1e-9, b["time"] - a["time"]),
                       data_wait_frac=(b["limiter_wait_s"] - a["limiter_wait_s"]) / max(1e-9, b["time"] - a["time"]))
        else:                            # too few to leave one out: the totals, first update included
            out.update(window_updates=b["updates"], s_per_update=b["update_s"] / b["updates"],
                       learner_updates_per_s=b["updates"] / max(1e-9, b["update_s"] + b["sampler_wait_s"]),
                       achieved_updates_per_s=None, data_wait_frac=None)
        losses = {k: v for k, v in b.items() if k.startswith("loss/")}
        out["losses"] = losses
        bad = [k for k, v in losses.items() if "loss" in k[5:] and (v is None or not math.isfinite(v))]
        if bad:
            out["errors"].append("non-finite loss in the cloud's last update: "
                                 + ", ".join(f"{k}={losses[k]}" for k in bad))
    got = [r for r in recs if r.get("env_step", 0) > 0]
    if len(got) >= 2 and got[-1]["time"] > got[0]["time"]:
        out["received_env_steps_per_s"] = (got[-1]["env_step"] - got[0]["env_step"]) / (got[-1]["time"] - got[0]["time"])
    rates = []
    for s in facts.get("edge_summaries", []):
        if s and s.get("t_run") and s.get("t_end", 0) > s["t_run"]:
            rates.append(s["counters"]["env_steps"] / (s["t_end"] - s["t_run"]))
    if rates:
        out.update(edge_env_steps_per_s=sum(rates), per_edge_env_steps_per_s=sum(rates) / len(rates),
                   edges_reporting=len(rates),
                   edge_policy_versions=[int(s["counters"].get("policy_version", 0))
                                         for s in facts["edge_summaries"] if s])
    if not out.get("edge_env_steps_per_s") and not out.get("received_env_steps_per_s"):
        out["errors"].append("the edges stepped no env step that reached the cloud")
    out["hours"] = hours_per_million(ratio, action_repeat, out.get("learner_updates_per_s"),
                                     out.get("edge_env_steps_per_s") or out.get("received_env_steps_per_s"))
    return out


def hours_per_million(ratio: float, action_repeat: int, updates_per_s: float | None,
                      env_steps_per_s: float | None) -> dict:
    """Hours for 1M env steps: the learner's (updates needed / updates per s), the edges'
    (1M / env steps per s) and the larger, which bounds the run."""
    needed = MILLION / action_repeat * ratio
    out = {"updates_needed": needed, "train_ratio": ratio, "action_repeat": action_repeat,
           "learner_h": needed / updates_per_s / 3600 if updates_per_s else None,
           "edges_h": MILLION / env_steps_per_s / 3600 if env_steps_per_s else None}
    known = [h for h in (out["learner_h"], out["edges_h"]) if h is not None]
    out["run_h"] = max(known) if known else None
    out["bound_by"] = None if len(known) < 2 else ("learner" if out["learner_h"] >= out["edges_h"] else "edges")
    if updates_per_s and env_steps_per_s:   # env steps/s that keep the learner busy
        out["env_steps_per_s_to_feed_learner"] = updates_per_s / ratio * action_repeat
    return out


def stack_check(args, facts: dict, result: dict, checks: Checks) -> None:
    name = f"stack cloud --device {args.device} + {args.edges} edges ({args.render} render, {args.e2e_s:.0f} s)"
    if result["errors"]:
        checks.add("FAIL", name, "; ".join(result["errors"]))
        return
    h = result["hours"]
    rate = result.get("learner_updates_per_s")
    checks.add("PASS", name, f"{result['updates']} updates ({result['s_per_update'] * 1000:.0f} ms each, "
               f"learner {'-' if rate is None else f'{rate:.2f}'} updates/s), edges "
               f"{result.get('edge_env_steps_per_s') or 0:.0f} env steps/s, policy v{result['policy_version']}, "
               f"pretraining {'done' if result['pretrain_done'] else 'NOT done'}; losses finite"
               + (f"; 1M env steps ~ {h['run_h']:.1f} h ({h['bound_by']}-bound)" if h.get("run_h") else ""))


# ---------------------------------------------------------------------------------------- report
def print_tables(args, env: dict, cells: list[dict], ratio: float, action_repeat: int) -> None:
    needed = MILLION / action_repeat * ratio
    print(f"\nLearner.update, preset {args.preset}, device {args.device}, {args.warmup} warm-up + {args.steps} timed "
          f"updates per cell on synthetic batches ({GRAPH_WARMUP} warm-up with CUDA graphs); h/1M = {needed:.0f} "
          f"updates (1M env steps / action repeat {action_repeat} x train ratio {ratio:g}) x the median step, the "
          f"learner alone; mode = train.compile (+graphs: train.cuda_graphs); float32 = matmul precision "
          f"{env['float32_matmul_precision']}, cuDNN TF32 {'on' if env['cudnn_allow_tf32'] else 'off'}")
    fmt = lambda v, spec: "-" if v is None else format(v, spec)     # noqa: E731
    print(f"| {'algo':<12} | {'precision':<9} | {'mode':<11} | {'status':<6} | {'first s':>8} | {'step ms':>8} | "
          f"{'h/1M':>6} | {'ops':>6} | {'GPU kernels':>11} | {'MFU':>4} | {'peak MiB':>8} | note")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    order = {m: i for i, m in enumerate(args.modes)}
    for c in sorted(cells, key=lambda c: (PRECISIONS.index(c["precision"]), ALGOS.index(c["algo"]),
                                          order.get(c["mode"], len(order)))):
        ok = c["status"] == "ok"
        mfu = f"{100 * c['mfu']:.0f}%" if ok and c.get("mfu") is not None else "-"
        note = (f"autocast {c.get('autocast')}" + (f", {c['graph_breaks']} graph breaks"
                                                   if compiled(c["mode"]) and c.get("graph_breaks") is not None else "")
                if ok else c.get("error") or "")
        print(f"| {c['algo']:<12} | {precision_name(c['precision']):<9} | {c['mode']:<11} | "
              f"{'PASS' if ok else c['status']:<6} | {fmt(c.get('first_update_s'), '.2f'):>8} | "
              f"{fmt(c['step_ms'] if ok else None, '.1f'):>8} | {fmt(c.get('h_per_1m') if ok else None, '.1f'):>6} | "
              f"{fmt(c.get('ops') if ok else None, 'd'):>6} | {fmt(c.get('gpu_kernels') if ok else None, 'd'):>11} | "
              f"{mfu:>4} | {fmt(c.get('peak_mem_mib') or None, '.0f'):>8} | {note}")


def print_stack(result: dict | None) -> None:
    if not result or "hours" not in result:
        return
    h = result["hours"]
    fmt = lambda v, f="{:.2f}": "-" if v is None else f.format(v)   # noqa: E731
    print(f"\nStack: {result.get('updates')} updates, {fmt(result.get('s_per_update'), '{:.3f}')} s per update "
          f"(Learner.update, the last {result.get('window_updates')}), learner {fmt(result.get('learner_updates_per_s'))} "
          f"updates/s with sampling waits, achieved {fmt(result.get('achieved_updates_per_s'))} updates/s "
          f"(waiting for data {fmt((result.get('data_wait_frac') or 0) * 100, '{:.0f}')}% of the time); edges "
          f"{fmt(result.get('edge_env_steps_per_s'), '{:.0f}')} env steps/s "
          f"({fmt(result.get('per_edge_env_steps_per_s'), '{:.0f}')} per edge), cloud received "
          f"{fmt(result.get('received_env_steps_per_s'), '{:.0f}')} env steps/s; policy v{result.get('policy_version')}"
          f" (edges hold {result.get('edge_policy_versions')})")
    print(f"Hours per 1M env steps at train ratio {h['train_ratio']:g} ({h['updates_needed']:.0f} updates): "
          f"learner {fmt(h['learner_h'])} h, edges {fmt(h['edges_h'])} h -> about {fmt(h['run_h'])} h "
          f"({h['bound_by'] or '?'}-bound)"
          + (f"; keeping the learner busy takes {h['env_steps_per_s_to_feed_learner']:.0f} env steps/s"
             if h.get("env_steps_per_s_to_feed_learner") else ""))


def save_outputs(out_dir: str, work: str, report: dict) -> None:
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, "gpu_check.json"), "w") as fh:
        json.dump(report, fh, indent=1, default=str)
    learners = sorted(n for n in os.listdir(work) if n.startswith("learner-") and n.endswith(".log")
                      and n != "learner-eager.log")
    for src, dst, cap in (("cloud/metrics.jsonl", "metrics.jsonl", 8 << 20), ("cloud.log", "cloud.log", 8 << 20),
                          ("edge-1.log", "edge-1.log", 8 << 20), ("learner-eager.log", "learner.log", 8 << 20),
                          *((n, n, 1 << 20) for n in learners)):
        path = os.path.join(work, src)
        if os.path.exists(path):
            with open(path, "rb") as fh:              # its last `cap` bytes: what comes back is bounded
                fh.seek(max(0, os.path.getsize(path) - cap))
                data = fh.read()
            with open(os.path.join(out_dir, dst), "wb") as fh:
                fh.write(data)


# ---------------------------------------------------------------------------------------- main
def parse(argv):
    ap = argparse.ArgumentParser(prog="selfdreamer-bench gpu-check", description=__doc__.splitlines()[0])
    ap.add_argument("--smoke", action="store_true", help="the CPU version: debug preset, tiny budgets, 2 edges "
                    "(the default when CUDA is not available)")
    ap.add_argument("--device", default="auto", help="auto (cuda if available, else a smoke run on cpu), cuda, cpu")
    ap.add_argument("--out", default=None, help="folder for gpu_check.json and the logs (default: $OUT, else none)")
    ap.add_argument("--preset", default=None, help="paper (full) / debug (smoke)")
    ap.add_argument("--budget-s", type=float, default=None, help="the whole run (full 450, smoke 120)")
    ap.add_argument("--e2e-s", type=float, default=None, help="seconds the edges run (full 180, smoke 20)")
    ap.add_argument("--edges", type=int, default=None, help="edge processes (full 8, smoke 2)")
    ap.add_argument("--workers", type=int, default=None, help="the cloud's ingest workers (full 4, smoke 1)")
    ap.add_argument("--render", choices=("faithful", "fast"), default="faithful",
                    help="env.render of the edges (faithful: the paper's shadows; see README)")
    ap.add_argument("--algos", nargs="+", choices=ALGOS, default=list(ALGOS))
    ap.add_argument("--precisions", nargs="+", choices=PRECISIONS, default=None,
                    help="full: 32 bf16; smoke: 32 (bf16 autocast is CUDA-only in the Learner)")
    ap.add_argument("--modes", nargs="+", choices=list(MODES), default=None,
                    help="learner modes: off (every --algos), and for --compile-algos off+graphs, scan, step, "
                         "step+graphs (+graphs: train.cuda_graphs, CUDA only); off and off+graphs run before the "
                         "stack, the compiled ones after it in the order given (default "
                         + " ".join(DEFAULT_MODES) + ")")
    ap.add_argument("--compile-algos", nargs="*", default=None,
                    help="algorithms with cells in the modes other than off, or 'all' (default: selfdreamer)")
    ap.add_argument("--warmup", type=int, default=None, help="untimed updates per cell (full 3, smoke 1; "
                    f"at least {GRAPH_WARMUP} with CUDA graphs)")
    ap.add_argument("--steps", type=int, default=None, help="timed updates per cell (full 10, smoke 1)")
    ap.add_argument("--costs", action=argparse.BooleanOptionalAction, default=None,
                    help="ops, GPU kernels and MFU per cell (learner_step's costs; default on; --no-costs: faster)")
    ap.add_argument("--learner-s", type=float, default=None,
                    help="bound on the mode-off process (full 150, smoke 60)")
    ap.add_argument("--graphs-s", type=float, default=None, help="bound on the off+graphs process (full 60, smoke 30)")
    ap.add_argument("--min-compile-s", type=float, default=None,
                    help="a compiled cell runs only if this much of the budget is left (full 75, smoke 10)")
    ap.add_argument("--compile-cap-s", type=float, default=None,
                    help="bound on one compiled cell (full: the budget left; smoke 15)")
    ap.add_argument("--startup-s", type=float, default=None,
                    help="bound on the cloud's start, and on the edges' (full 150, smoke 90)")
    ap.add_argument("--probe-steps", type=int, default=40, help="policy steps per renderer in the render probe")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config for learner, cloud and edges")
    ap.add_argument("--cloud-set", action="append", default=[], metavar="KEY=VALUE", help="the cloud's only")
    ap.add_argument("--learner-set", action="append", default=[], metavar="KEY=VALUE", help="the learner table's only")
    ap.add_argument("--skip-learner", action="store_true")
    ap.add_argument("--skip-stack", action="store_true")
    ap.add_argument("--inject-nan", nargs="*", default=[], metavar="ALGO",
                    help="NaN rewards in these algorithms' learner-table batches (to see the FAIL path)")
    args = ap.parse_args(argv)
    import torch
    cuda = torch.cuda.is_available()
    if args.device == "auto":
        args.device = "cuda" if cuda and not args.smoke else "cpu"
    if args.device.startswith("cuda") and not cuda:
        ap.error(f"--device {args.device}: CUDA is not available here (torch {torch.__version__})")
    args.smoke = args.smoke or not args.device.startswith("cuda")
    profile = PROFILES["smoke" if args.smoke else "full"]
    for key, value in profile.items():
        if getattr(args, key, None) is None:
            setattr(args, key, value)
    if args.compile_algos is None:
        args.compile_algos = ["selfdreamer"]
    args.modes = list(dict.fromkeys(args.modes or DEFAULT_MODES))
    if args.warmup < 0 or args.steps < 1:
        ap.error(f"--warmup {args.warmup} --steps {args.steps}: warm-up >= 0 and at least 1 timed update")
    bad = [a for a in args.compile_algos if a not in (*ALGOS, "all")]
    if bad:
        ap.error(f"--compile-algos: unknown {bad} (allowed: {', '.join(ALGOS)}, all)")
    args.out = args.out or os.environ.get("OUT") or None
    return args


def main(argv=None) -> int:
    args = parse(argv)
    budget = Budget(args.budget_s)
    checks = Checks()
    env = environment()
    print_environment(env)
    from selfdreamer.common.config import load_config
    from selfdreamer.common.config.net import train_ratio
    cfg = load_config(args.preset, overrides=list(args.set))
    ratio, repeat = train_ratio(cfg), cfg.env.action_repeat
    needed = MILLION / repeat * ratio
    others = " ".join(m for m in args.modes if m != "off")
    learner = ("no learner cells" if args.skip_learner else
               f"learner {len(args.algos) if 'off' in args.modes else 0} algos x {args.precisions} in mode off, "
               f"{' '.join(mode_algos(args)) or 'no algorithm'} in {others or 'no other mode'} "
               f"({args.warmup}+{args.steps} updates)")
    stack_text = ("no stack" if args.skip_stack else
                  f"the cloud + {args.edges} edges ({args.render} render) for {args.e2e_s:.0f} s")
    print(f"gpu-check: {'SMOKE (cpu) ' if args.smoke else ''}preset {args.preset}, device {args.device}, budget "
          f"{args.budget_s:.0f} s: {learner}, then {stack_text}; train ratio {ratio:g} updates/policy step, "
          f"action repeat {repeat}", flush=True)
    work = tempfile.mkdtemp(prefix="sd-gpu-check-")
    report = {"environment": env, "args": vars(args), "work": work, "train_ratio": ratio, "action_repeat": repeat}
    cells: list[dict] = []
    stack = best = None
    try:
        if not args.skip_learner:
            skip_unplanned(args, checks)
            if not args.device.startswith("cuda"):
                cells += no_cuda_graphs(args, checks)
            reserve = 0.0 if args.skip_stack else args.e2e_s + args.stack_overhead_s
            cells += run_uncompiled(args, work, budget, checks, reserve, needed)
        if not args.skip_stack:
            report["render_probe"] = render_probe(args, work, checks)
            if report["render_probe"] is not None:
                facts = run_stack(args, work, budget)
                stack = analyse_stack(facts, ratio, repeat, cfg.train.pretrain)
                stack_check(args, facts, stack, checks)
                report["stack"] = {k: v for k, v in facts.items() if k not in ("records",)} | {"result": stack}
            else:
                checks.add("SKIP", "stack", "the render probe failed: edges cannot render here")
        if not args.skip_learner:
            cells += run_compile_cells(args, work, budget, checks, needed)
            report["best"] = best = fastest(args, cells)
            print_tables(args, env, cells, ratio, repeat)
            print_fastest(args, best)
        report["learner_cells"] = cells
        print_stack(stack)
    finally:
        CHILDREN.close()                         # an exception on the way: nothing stays behind
        report["checks"] = checks.rows
        report["wall_s"] = budget.used()
        if args.out:
            save_outputs(args.out, work, report)
        if not os.environ.get("SD_GPU_CHECK_KEEP"):
            shutil.rmtree(work, ignore_errors=True)
    passed, failed, skipped = checks.count("PASS"), checks.count("FAIL"), checks.count("SKIP")
    print(f"\ngpu-check: {passed} passed, {failed} failed, {skipped} skipped in {budget.used():.0f} s "
          f"(budget {args.budget_s:.0f} s)"
          + (f"; best learner cell {best['algo']} {precision_name(best['precision'])} mode={best['mode']} "
             f"{best['step_ms']:.1f} ms/update = {best['h_per_1m']:.2f} h per 1M env steps"
             if best and best.get("mode") else "")
          + (f"; JSON and logs in {args.out}" if args.out else ""), flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
