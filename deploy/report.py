"""The end-of-run report: bandwidth and return curves as one PNG, and an HTML page around it.

    selfdreamer-report LOGDIR            (python -m selfdreamer.deploy.report LOGDIR)
    write_report(logdir) -> [report.html, report.png]

Reads what the run left in its logdir:
- `stats.jsonl`: every EdgeStats / CloudStats message the launcher received (one JSON object per
  line with `kind` "edge" or "cloud"), for the per-edge bandwidth, policy versions and losses;
- `metrics.jsonl` files below the logdir (the cloud's or selfdreamer-train's: one schema,
  cloud/telemetry/schema.py; not those of the other learner ranks under `ranks/`): `train_return`
  at `env_step` in the kind "stats" rows, `eval_return` +- `eval_return_std` at `eval_env_step` in
  the kind "eval" rows, and the counters (policy version, updates, bytes stored, downlink,
  `loss/*`) against time.
Either may be missing. A cloud-only logdir (the edges ran elsewhere: no stats.jsonl) gets its curves
from metrics.jsonl alone; only the savings factor needs the edges' raw byte counts. The report says
what it had. The launcher writes it at shutdown. Only the named return fields are drawn as returns
(never `train_return_policy_version` or `eval_policy_version`, which are versions).
"""
from __future__ import annotations

import argparse
import base64
import html
import io
import json
import math
import sys
import time
from collections import defaultdict
from pathlib import Path

from .progress import human, human_bytes


def read_jsonl(path: Path) -> list[dict]:
    out = []
    try:
        with open(path) as fh:
            for line in fh:
                line = line.strip()
                if line:
                    try:
                        out.append(json.loads(line))
                    except json.JSONDecodeError:       # a line torn by a crash
                        continue
    except OSError:
        pass
    return out


def load(logdir: Path) -> dict:
    stats = read_jsonl(logdir / "stats.jsonl")
    edges: dict[str, list[dict]] = defaultdict(list)
    cloud: list[dict] = []
    for rec in stats:
        if rec.get("kind") == "edge" and "edge_id" in rec:
            edges[rec["edge_id"]].append(rec)
        elif rec.get("kind") == "cloud":
            cloud.append(rec)
    metrics_files = sorted(p for p in logdir.rglob("metrics.jsonl")       # ranks/<r>/: rank r's own rows
                           if p.is_file() and "ranks" not in p.relative_to(logdir).parts[:-1])
    metrics = sorted((r for p in metrics_files for r in read_jsonl(p) if isinstance(r, dict)),
                     key=lambda r: r["time"] if _num(r.get("time")) else 0.0)
    times = [r["time"] for r in stats + metrics if _num(r.get("time"))]
    return {"edges": dict(sorted(edges.items())), "cloud": cloud, "metrics": metrics,
            "metrics_files": metrics_files, "t0": min(times) if times else 0.0}


def _num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _is_eval(rec: dict) -> bool:
    return rec.get("kind") == "eval"


def stats_records(data: dict) -> list[dict]:
    """The metrics.jsonl rows of the learner's counters (kind "stats")."""
    return [r for r in data["metrics"] if _num(r.get("time")) and r.get("kind") == "stats"]


def _returns(data: dict) -> tuple[dict, list, list, list]:
    """Train rows per edge, eval (env_step, mean, std) from the edges' rows, and from metrics.jsonl
    the train curve (env_step, train_return) and the evaluations (eval_env_step, mean, std)."""
    train: dict[str, dict] = defaultdict(dict)
    evals: dict[float, list] = defaultdict(list)
    for edge, recs in data["edges"].items():
        seen = set()
        for rec in recs:
            for step, ret, version, is_eval in rec.get("returns", []):
                key = (step, ret, version, is_eval)
                if key in seen:
                    continue
                seen.add(key)
                if is_eval:
                    evals[step].append(ret)
                else:
                    train[edge][step] = ret
    eval_pts = sorted((s, sum(v) / len(v), math.sqrt(sum((r - sum(v) / len(v)) ** 2 for r in v) / len(v)))
                      for s, v in evals.items())
    cloud_train, cloud_eval = [], {}
    for rec in data["metrics"]:
        if _is_eval(rec):
            step = rec.get("eval_env_step")
            if _num(step) and _num(rec.get("eval_return")):
                std = rec.get("eval_return_std")
                cloud_eval[step] = (step, rec["eval_return"], std if _num(std) else 0.0)
        elif rec.get("kind") == "stats" and _num(rec.get("env_step")) and _num(rec.get("train_return")):
            cloud_train.append((rec["env_step"], rec["train_return"]))
    return train, eval_pts, sorted(cloud_train), sorted(cloud_eval.values())


def full_eval_curve(metrics) -> list:
    """[(env_step, eval_return_full, std)] of the eval records that have one (train.eval_full)."""
    out = {}
    for rec in metrics:
        if _is_eval(rec) and _num(rec.get("eval_return_full")):
            step = rec.get("eval_env_step")
            std = rec.get("eval_return_full_std")
            if _num(step):
                out[step] = (step, rec["eval_return_full"], std if _num(std) else 0.0)
    return sorted(out.values())


def figure(data: dict):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(16, 8.5), constrained_layout=True)
    t0 = data["t0"]
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    col = {e: colours[i % len(colours)] for i, e in enumerate(data["edges"])}

    def minutes(recs):
        return [(r["time"] - t0) / 60 for r in recs]

    # the cloud's own records: CloudStats the launcher received, else its metrics.jsonl (cloud-only)
    mstats = stats_records(data)
    cloud = data["cloud"] or [{"time": r["time"], "counters": {k: v for k, v in r.items() if _num(v)},
                               "losses": {k[5:]: v for k, v in r.items() if k.startswith("loss/") and _num(v)}}
                              for r in mstats]

    def cloud_line(ax, key, style, label, **kw):
        pts = [((r["time"] - t0) / 60, r["counters"][key]) for r in cloud if _num(r["counters"].get(key))]
        if pts:
            ax.plot(*zip(*pts), style, label=label, **kw)

    ax = axes[0, 0]
    for e, recs in data["edges"].items():
        c = [r["counters"] for r in recs]
        ax.plot(minutes(recs), [x.get("raw_bytes", math.nan) for x in c], "--", color=col[e], label=f"{e} raw")
        ax.plot(minutes(recs), [x.get("wire_bytes", math.nan) for x in c], "-", color=col[e], label=f"{e} wire")
    if not data["edges"]:               # cloud-only: what the cloud received and stored (wire bytes)
        cloud_line(ax, "bytes_stored", "-", "cloud: chunks stored (wire)", color="tab:blue")
        cloud_line(ax, "bytes_received", ":", "cloud: bytes received", color="tab:gray")
    _style(ax, "Uplink: raw vs on the wire (cumulative)", "minutes", "bytes", log=True)

    ax = axes[0, 1]
    for e, recs in data["edges"].items():
        pts = [((r["time"] - t0) / 60, r["counters"]["raw_bytes"] / r["counters"]["wire_bytes"])
               for r in recs if r["counters"].get("wire_bytes") and "raw_bytes" in r["counters"]]
        if pts:
            ax.plot(*zip(*pts), color=col[e], label=e)
    _style(ax, "Savings factor raw / wire", "minutes", "x",
           empty="no data" if data["edges"] else "no data: the edges count raw bytes\n(stats.jsonl of a launcher)")

    ax = axes[0, 2]
    for e, recs in data["edges"].items():
        c = [r["counters"] for r in recs]
        ax.plot(minutes(recs), [x.get("weights_bytes", math.nan) for x in c], "-", color=col[e], label=f"{e} weights")
        ax.plot(minutes(recs), [x.get("wire_bytes", math.nan) for x in c], ":", color=col[e], label=f"{e} uplink")
    if not data["edges"]:
        cloud_line(ax, "downlink_bytes_per_edge", "-", "weights sent per edge", color="tab:blue")
        cloud_line(ax, "uplink_bytes_per_edge", ":", "uplink stored per edge", color="tab:blue")
    _style(ax, "Downlink weights vs uplink wire (cumulative)", "minutes", "bytes", log=True)

    ax = axes[1, 0]
    train, eval_pts, cloud_train, cloud_eval = _returns(data)
    for e, rows in train.items():
        if rows:
            ax.plot(*zip(*sorted(rows.items())), ".", color=col.get(e), label=f"{e} train", alpha=0.7)
    if cloud_train and not any(train.values()):       # the edges' own episodes take precedence
        ax.plot(*zip(*cloud_train), ".-", color="tab:blue", lw=0.8, ms=3, label="train (cloud mean)")
    evals = cloud_eval or eval_pts                    # the cloud's eval records, else the edges' rows
    if evals:
        xs, mean, std = (list(v) for v in zip(*evals))
        ax.fill_between(xs, [m - s for m, s in zip(mean, std)], [m + s for m, s in zip(mean, std)],
                        color="black", alpha=0.15, lw=0, label="eval ± std")
        ax.plot(xs, mean, "o-", color="black", label="eval (mean)")
    full = full_eval_curve(data["metrics"])           # train.eval_full: the same episodes, every frame kept
    if full:
        ax.plot(*zip(*[(s, m) for s, m, _ in full]), "s--", color="tab:red", label="eval, every frame kept")
    _style(ax, "Returns against env steps", "env steps", "return")

    ax = axes[1, 1]
    if cloud:
        ax.plot(minutes(cloud), [r["counters"].get("policy_version", math.nan) for r in cloud], color="black",
                lw=2.5, label="cloud policy version")
        for e, recs in data["edges"].items():
            ax.plot(minutes(recs), [r["counters"].get("policy_version", math.nan) for r in recs], color=col[e],
                    label=f"{e} acts with")
        upd = ax.twinx()
        upd.plot(minutes(cloud), [r["counters"].get("updates", math.nan) for r in cloud], "--", color="tab:purple",
                 label="updates")
        upd.set_ylabel("updates", color="tab:purple")
    _style(ax, "Policy version and learner updates", "minutes", "version")

    ax = axes[1, 2]
    for name in pick_losses({k for r in cloud for k in r.get("losses", {})}):
        ax.plot(minutes(cloud), [r["losses"].get(name, math.nan) for r in cloud], label=name)
    _style(ax, "Losses", "minutes", "")
    return fig


LOSS_ORDER = ("model_loss", "reward_loss", "kl_loss", "image_loss", "swav_loss", "temp_loss",
              "act_action_loss", "act_transition_loss", "tpc_loss", "actor_loss", "critic_loss")


def pick_losses(names) -> list[str]:
    """The objectives (`*_loss`) among the learner's diagnostics, in a fixed order, at most 8."""
    pool = [n for n in names if n.endswith("_loss")] or list(names)
    rank = {n: i for i, n in enumerate(LOSS_ORDER)}
    return sorted(pool, key=lambda n: (rank.get(n, len(rank)), n))[:8]


def _style(ax, title: str, xlabel: str, ylabel: str, log: bool = False, empty: str = "no data") -> None:
    ax.set_title(title, fontsize=11)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    if log and any(line.get_ydata().size and (line.get_ydata() > 0).any() for line in ax.get_lines()):
        ax.set_yscale("log")
    if ax.get_lines():
        ax.legend(fontsize=8, loc="best")
    else:
        ax.text(0.5, 0.5, empty, ha="center", va="center", transform=ax.transAxes, color="grey")


def summary_rows(data: dict) -> list[list[str]]:
    rows = []
    for e, recs in data["edges"].items():
        c = recs[-1]["counters"]
        raw, wire = c.get("raw_bytes"), c.get("wire_bytes")
        rows.append([e, human(c.get("env_steps", c.get("steps"))), human(c.get("episodes")), human_bytes(raw), human_bytes(wire),
                     f"{raw / wire:.1f}x" if raw and wire else "-", human_bytes(c.get("weights_bytes")),
                     human(c.get("policy_version"))])
    return rows


def write_report(logdir: str | Path) -> list[Path]:
    logdir = Path(logdir)
    data = load(logdir)
    fig = figure(data)
    png = logdir / "report.png"
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    import matplotlib.pyplot as plt
    plt.close(fig)
    png.write_bytes(buf.getvalue())
    mstats = stats_records(data)
    cloud_last = (data["cloud"][-1]["counters"] if data["cloud"] else
                  {k: v for k, v in mstats[-1].items() if _num(v) and k != "time" and not k.startswith("loss/")}
                  if mstats else {})
    nostats = " (no stats.jsonl: the edges ran elsewhere)" if data["metrics"] and not data["edges"] else ""
    head = ["edge", "env steps", "episodes", "raw", "wire", "savings", "weights in", "policy"]
    table = "".join(f"<th>{h}</th>" for h in head)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(v)}</td>" for v in row) + "</tr>"
                   for row in summary_rows(data))
    cloud_items = "".join(f"<li>{html.escape(k)}: {html.escape(human(v))}</li>" for k, v in sorted(cloud_last.items()))
    counts = (f"{len(data['edges'])} edges, {sum(len(r) for r in data['edges'].values())} edge reports, "
              f"{len(data['cloud'])} cloud reports, {len(data['metrics'])} metrics records")
    sources = [str(logdir / "stats.jsonl")] + [str(p) for p in data["metrics_files"]]
    page = f"""<!doctype html><html lang="en"><head><meta charset="utf-8"><title>SelfDreamer run report</title>
<style>body{{font:14px system-ui,sans-serif;margin:20px;color:#222}}table{{border-collapse:collapse}}
td,th{{border:1px solid #ddd;padding:4px 10px;text-align:right}}th{{background:#f4f4f4}}img{{max-width:100%}}</style>
</head><body><h1>SelfDreamer run report</h1>
<p>{html.escape(str(logdir))}, written {time.strftime('%Y-%m-%d %H:%M:%S')}: {counts}.</p>
<img alt="bandwidth and return curves" src="data:image/png;base64,{base64.b64encode(buf.getvalue()).decode()}">
<h2>Edges at the end</h2><table><tr>{table}</tr>{body or f'<tr><td colspan="8">no edge statistics{nostats}</td></tr>'}</table>
<h2>Cloud counters at the end{' (metrics.jsonl)' if cloud_last and not data['cloud'] else ''}</h2><ul>{cloud_items or '<li>no cloud statistics</li>'}</ul>
<p>Sources: {html.escape(', '.join(sources))}</p></body></html>"""
    out = logdir / "report.html"
    out.write_text(page)
    return [out, png]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="selfdreamer-report", description=__doc__.split("\n")[0])
    p.add_argument("logdir")
    args = p.parse_args(argv)
    if not Path(args.logdir).is_dir():
        print(f"selfdreamer-report: {args.logdir} is not a folder", file=sys.stderr)
        return 2
    for path in write_report(args.logdir):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
