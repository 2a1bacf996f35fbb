"""The reproduction's outputs: table.md (laid out like the paper's table) and curves.png."""
from __future__ import annotations

import os

import numpy as np

from . import paper_tables as paper
from .plan import NATURAL, Scale
from .results import cell

COLORS = {"dreamer": "tab:blue", "tpc": "tab:orange", "dreamerpro": "tab:green", "selfdreamer": "tab:red"}
MODES = {"single": "single process (`selfdreamer-train`)",
         "distributed": "distributed (`selfdreamer-cloud` + `selfdreamer-edge` over Zenoh on loopback)"}


def _num(x: float) -> str:
    return f"{x:.0f}" if abs(x) >= 100 else f"{x:.1f}" if abs(x) >= 10 else f"{x:.2f}"


def ours(c: dict, full: dict | None = None) -> str:
    """A cell of our numbers; with full (the cell of the full-observation evaluations, when there
    are any), those follow as `; every frame kept: m ± s`."""
    if c["n"] == 0:
        return "—"
    lo, hi = c["env_steps_min"], c["env_steps_max"]
    text = f"{_num(c['mean'])} ± {_num(c['std'])} @ {lo:,}" + ("" if lo == hi else f"-{hi:,}")
    u_lo, u_hi = c.get("updates_min"), c.get("updates_max")
    if u_lo is not None:
        text += f" ({u_lo:,} updates)" if u_lo == u_hi else f" ({u_lo:,}-{u_hi:,} updates)"
    if c["n"] < c["runs"]:
        text += f" ({c['n']}/{c['runs']} seeds)"
    if c["done"] < c["runs"]:
        text += " (not finished)"
    if full and full["n"]:
        text += f"; every frame kept: {_num(full['mean'])} ± {_num(full['std'])}"
        if full["n"] < c["n"]:
            text += f" ({full['n']}/{c['n']} seeds)"
    return text


def period_text(table: int, period: int) -> str:
    t = paper.TABLES[table]
    text = "P=1 (every frame kept)" if period == 1 else f"P={period} (one frame in {period} kept)"
    if period != t["period"]:
        text += f"; the paper's table: P={t['period']}"
    if not t["period_stated"]:
        text += " (the paper does not state P for this table; read as P=1, see paper_tables.py)"
    return text


def background_text(background: str, evaluated: str = "") -> str:
    if background == "none":
        return "none (the DMC default)"
    if background == "procedural":
        text = ("natural, the procedural moving background of edge/background.py (no --background-dir; "
                "the paper used natural videos)")
    else:
        text = f"natural, the videos of `{background}`"
    if evaluated:
        text += f", evaluated on {evaluated}"
    return text + (f"; every algorithm with DreamerPro's natural-background settings "
                   f"({', '.join(f'`{x}`' for x in NATURAL)})")


def _values(records: list[dict], key: str) -> str:
    """One value, or each with its run count, of a record field."""
    seen: dict = {}
    for r in records:
        seen[r.get(key)] = seen.get(r.get(key), 0) + 1
    show = lambda v: f"{v:,}" if isinstance(v, int) and not isinstance(v, bool) else f"{v}"
    if len(seen) == 1:
        return show(next(iter(seen)))
    return ", ".join(f"{show(v)} ({n} runs)" for v, n in seen.items())


def table_md(table: int, records: list[dict], tasks: list[str], algos: list[str], scale: Scale, *,
             env_steps: int, period: int, background: str, mode: str, seeds: int, out: str,
             options: tuple[str, ...] = (), variants: tuple[str, ...] = ()) -> str:
    """The paper's layout: a row per task; per algorithm our column (then one per --vary variant)
    and the paper's."""
    t = paper.TABLES[table]
    evaluated = _values(records, "eval_background") if records and background != "none" else ""
    eps = _values(records, "eval_eps") if records else scale.eval_eps
    every = _values(records, "eval_every") if records else scale.eval_every
    precision = _values(records, "precision") if records else "32"
    lines = [f"# Table {table} reproduced: {t['caption']}", "",
             f"**Scale: {scale.name}**: {scale.about}. Budget: {env_steps:,} env steps per run "
             f"(the paper's: {paper.PAPER_ENV_STEPS:,}).", "",
             f"- The paper's numbers: {paper.SOURCE}, Table {table} (final return, mean ± std over runs).",
             f"- Setting: {period_text(table, period)}; background: {background_text(background, evaluated)}; "
             f"mode: {MODES[mode]}; "
             f"preset `{scale.preset}`; " + (f"seeds 0-{seeds - 1} ({seeds} per cell)." if seeds > 1 else "seed 0 (1 per cell)."),
             f"- Evaluation: every {every} env steps (`train.eval_every`), {eps} episode(s) each "
             f"(`train.eval_eps`), the policy's mode; precision `train.precision` {precision}.",
             f"- Ours: mean ± std over seeds (numpy, ddof 0) of each run's final eval return, `@` the env step of "
             f"that evaluation (a range when the seeds' differ), then the learner's updates by then."]
    if options:
        lines.append(f"- Options (the --set values that differ from the plan's setup and define these runs): "
                     f"{', '.join(f'`{o}`' for o in options)}.")
    if variants:
        lines.append(f"- Variants (--vary): {', '.join(f'`{v}`' for v in variants)}, each over the same setup "
                     f"and seeds as the plain `ours` column beside it.")
    if any(r.get("final_return_full") is not None for r in records):
        lines.append("- Every frame kept: the same evaluation episodes (same seeds) played with P=1 input "
                     "(`train.eval_full`), while training data stays masked.")
    lines.append("")
    columns = ("", *variants)
    head = ["Task"] + [f"{paper.ALGO_NAMES[a]} ({w})" for a in algos
                       for w in [*(f"ours, {v}" if v else "ours" for v in columns), "paper"]]
    lines.append("| " + " | ".join(head) + " |")
    lines.append("|" + "---|" * len(head))
    for task in tasks:
        row = [paper.TASK_NAMES.get(task, task)]
        for algo in algos:
            m, s = paper.paper_cell(table, task, algo)
            bold = (task, algo) in paper.BOLD[table]
            row += [ours(cell(records, task, algo, variant=v), cell(records, task, algo, "final_return_full", v))
                    for v in columns]
            row.append(f"**{m} ± {s}**" if bold else f"{m} ± {s}")
        lines.append("| " + " | ".join(row) + " |")
    counts = {k: sum(r["status"] == k for r in records) for k in ("done", "partial", "failed", "not started")}
    lines += ["", f"Runs: {', '.join(f'{v} {k}' for k, v in counts.items())} (of {len(records)}); "
              f"run folders under `{os.path.join(out, 'runs')}`; curves in `curves.png`, records in "
              f"`results.json`. (Bold: as printed in the paper.)", ""]
    return "\n".join(lines)


def mean_band(curves: list[list[list[float]]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Seeds' curves on the union of their env steps (each interpolated within its own range):
    (steps, mean, std) over the seeds that reach each step."""
    steps = np.array(sorted({p[0] for c in curves for p in c}), dtype=float)
    rows = []
    for c in curves:
        xs, ys = np.array([p[0] for p in c], float), np.array([p[1] for p in c], float)
        row = np.interp(steps, xs, ys)
        row[(steps < xs[0]) | (steps > xs[-1])] = np.nan
        rows.append(row)
    rows = np.array(rows)
    return steps, np.nanmean(rows, axis=0), np.nanstd(rows, axis=0)


VARIANT_STYLES = ("-", "--", "-.", (0, (5, 1, 1, 1, 1, 1)))
VARIANT_MARKERS = ("", "o", "s", "^")


def curves_png(path: str, table: int, records: list[dict], tasks: list[str], algos: list[str],
               title: str, paper_lines: bool, variants: tuple[str, ...] = ()) -> None:
    """Eval return vs env steps, one panel per task, one colour per algorithm (a line style per
    --vary variant, the table's own setup solid): the mean over seeds and a band of ± one std; the
    full-observation evaluations (train.eval_full), where there are any, dotted in the same colour;
    with paper_lines, the paper's final return as a thin dashed line."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    cols = min(3, len(tasks))
    rows = -(-len(tasks) // cols)
    fulls = any(r.get("curve_full") for r in records)
    entries = len(algos) * (1 + len(variants)) * (2 if fulls else 1)   # legend lines of a panel, at most
    below = entries > 2                      # then the legend goes under its panel, not over the curves
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, (3.2 + (0.2 * entries + 0.3 if below else 0)) * rows),
                             squeeze=False)
    for ax, task in zip(axes.flat, tasks):
        for algo in algos:
            color = COLORS.get(algo)
            for i, v in enumerate(("", *variants)):
                rs = [r for r in records if r["task"] == task and r["algo"] == algo and r.get("variant", "") == v]
                name = paper.ALGO_NAMES[algo] + (f", {v}" if v else "")
                curves = [r["curve"] for r in rs if r["curve"]]
                if curves:
                    steps, mean, std = mean_band(curves)
                    ax.plot(steps, mean, color=color, linestyle=VARIANT_STYLES[i % len(VARIANT_STYLES)],
                            label=f"{name} (n={len(curves)})")
                    ax.fill_between(steps, mean - std, mean + std, color=color, alpha=0.2 / (1 + i), linewidth=0)
                full = [r["curve_full"] for r in rs if r.get("curve_full")]
                if full:
                    steps, mean, _ = mean_band(full)
                    ax.plot(steps, mean, color=color, linestyle=":", marker=VARIANT_MARKERS[i % len(VARIANT_MARKERS)],
                            markersize=4, label=f"{name}, every frame kept (n={len(full)})")
            if paper_lines:
                ax.axhline(paper.paper_cell(table, task, algo)[0], color=color, linestyle="--", linewidth=1)
        ax.set_title(paper.TASK_NAMES.get(task, task))
        ax.set_xlabel("env steps")
        ax.set_ylabel("eval return")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0] and below:
            ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.22), frameon=False)
        elif ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, loc="best")
    for ax in list(axes.flat)[len(tasks):]:
        ax.set_visible(False)
    fig.suptitle(title, fontsize=9, wrap=True)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
