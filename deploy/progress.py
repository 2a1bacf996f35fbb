"""One compact line of progress for a terminal: env steps, updates, returns, savings.

    format_progress(state.summary(), elapsed_s=93.0)
    '1:33 | env 12.3k | upd 450 (4.1/s) | policy v9 lag 1 | return 31.2 eval 40.5 | up 2.1 MB wire / 88 MB raw (42x) | down 1.4 MB | edges 2/2'

The summary is RunState.summary() (deploy/dashboard/state.py); missing numbers are left out, so
the line also works for a run that reports only some of them (the single-process loop, say).
"""
from __future__ import annotations

from selfdreamer.common.units import human, human_bytes


def clock(seconds: float) -> str:
    s = int(max(0, seconds))
    h, m, s = s // 3600, s // 60 % 60, s % 60
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


def format_progress(summary: dict, elapsed_s: float | None = None) -> str:
    g = summary.get
    parts = [clock(elapsed_s)] if elapsed_s is not None else []
    if g("env_steps") is not None:
        parts.append(f"env {human(g('env_steps'))}")
    if g("updates") is not None:
        rate = f" ({g('updates_per_s'):.1f}/s)" if g("updates_per_s") is not None else ""
        parts.append(f"upd {human(g('updates'))}{rate}")
    if g("policy_version") is not None:
        lag = f" lag {g('max_lag'):.0f}" if g("max_lag") is not None else ""
        parts.append(f"policy v{g('policy_version'):.0f}{lag}")
    if g("train_return") is not None or g("eval_return") is not None:
        ret = f"return {human(g('train_return'))}"
        if g("eval_return") is not None:
            ret += f" eval {human(g('eval_return'))}"
        parts.append(ret)
    if g("wire_bytes"):
        savings = f" ({g('savings'):.0f}x)" if g("savings") else ""
        parts.append(f"up {human_bytes(g('wire_bytes'))} wire / {human_bytes(g('raw_bytes'))} raw{savings}")
    if g("weights_bytes"):
        parts.append(f"down {human_bytes(g('weights_bytes'))}")
    if g("edges_known") is not None:
        parts.append(f"edges {g('edges_alive', 0)}/{g('edges_known')}")
    if not g("edges_known") and g("updates") is None:
        parts.append("waiting for statistics")
    return " | ".join(parts)
