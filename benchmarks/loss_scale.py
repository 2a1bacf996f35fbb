"""How hard each world-model loss term pulls on the encoder and the RSSM at initialisation.

    selfdreamer-bench loss-scale [--preset small|paper] [--task cheetah_run] [--data env|synthetic]
                                 [--seed 0] [--threads N] [--set KEY=VALUE ...] [--json FILE]
                                 [--act-scales 1 10 30 100]

For a freshly initialised selfdreamer learner, one batch (a few random-policy episodes of the
task, frame-masked at env.mask_period and padded as the replay pads them; or synthetic noise), the
gradient norm that each loss term alone puts on the encoder's and on the RSSM's parameters:
DreamerPro's reconstruction-free terms (swav, temp, kl, reward; the reference builds no discount
head for DMC, so there is none here; the KL also without its free nats, since at initialisation
its mean is often below them and its gradient then 0), their scaled sum, and ACT's -J_A and -J_T under both
agent.act.reduction values (mean: each sum of Eqs. 4 and 6 divided by its number of terms; sum:
the paper's literal sums). -J_A trains only the action prototypes, so its rows are 0: ACT reaches
the world model only through J_T's second term. The ratio columns divide by the DreamerPro sum's
norm. Nothing is stepped. Learner.model_pass is the learner's own forward pass; ACT's pairs are the
learner's (the warm-up step dropped, agent.proto.warm_up).

--act-scales S ...: ACT's gradient share across agent.act.scale (reduction mean), from the same
gradients (they are linear in the scale): per scale s, ACT's weighted gradient g_A = s (scale_action
grad -J_A + scale_transition grad -J_T) on the encoder and on the RSSM, its norm, its ratio to the
DreamerPro sum's gradient g_P, and its share of the sum g = g_P + g_A, <g_A, g> / |g|^2 (the
DreamerPro terms' share is 1 minus it; it can leave [0, 1] where the two pull apart), and the
cosine between g_A and g_P. Printed as a second table, and as `act_scales` in the --json result.
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import torch

from selfdreamer.cloud.learn import Learner
from selfdreamer.cloud.learn.batch import synthetic_batch
from selfdreamer.cloud.learn.losses import act_losses, kl_balance, transition_pairs
from selfdreamer.common.config import load_config

from .table import print_table, write_json

DREAMERPRO = ("swav", "temp", "kl", "reward")


def env_batch(cfg, rng: np.random.Generator, episodes: int) -> tuple[dict, int]:
    """B windows of T steps from `episodes` uniform-random-policy episodes (the reference's
    prefill policy): padded frames (Step.obs), actions, rewards, is_first, kept."""
    from selfdreamer.edge.env_factory import make_env

    from .rollout import random_steps
    with make_env(cfg.env, seed=int(rng.integers(1 << 31))) as env:
        eps = [list(random_steps(env, rng)) for _ in range(episodes)]
        action_dim = env.action_dim
    B, T = cfg.train.batch, cfg.train.length
    windows = []
    for _ in range(B):
        steps = eps[int(rng.integers(len(eps)))]
        if len(steps) < T:
            raise ValueError(f"train.length {T} exceeds an episode's {len(steps)} steps")
        start = int(rng.integers(0, len(steps) - T + 1))
        windows.append(steps[start:start + T])
    pick = lambda f, dtype: np.asarray([[f(s) for s in w] for w in windows], dtype)
    return {"image": pick(lambda s: s.obs, np.uint8), "action": pick(lambda s: s.action, np.float32),
            "reward": pick(lambda s: s.reward, np.float32), "discount": pick(lambda s: s.discount, np.float32),
            "is_first": pick(lambda s: s.is_first, bool), "kept": pick(lambda s: s.kept, bool)}, action_dim


def _norm(grads) -> float:
    return float(torch.sqrt(sum((g.float() ** 2).sum() for g in grads if g is not None)
                            if any(g is not None for g in grads) else torch.zeros(())))


def run(args) -> dict:
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = load_config(args.preset, overrides=["agent.algo=selfdreamer", f"env.task={args.task}", *args.set])
    rng = np.random.default_rng(args.seed)
    t0 = time.perf_counter()
    if args.data == "env":
        batch, action_dim = env_batch(cfg, rng, args.episodes)
    else:
        action_dim = 6
        batch = synthetic_batch(cfg, action_dim, rng)
    data_s = time.perf_counter() - t0
    learner = Learner.of(cfg, action_dim, "cpu", seed=args.seed)
    groups = {"encoder": list(learner.policy.encoder.parameters()), "rssm": list(learner.policy.rssm.parameters())}
    t0 = time.perf_counter()
    wm = learner.model_pass(batch)
    pairs = transition_pairs(wm.action, wm.post.deter, wm.is_first, cfg.agent.proto.warm_up)   # the learner's
    n_pairs = int(pairs[2].sum())
    terms = {k: (wm.losses[k], "", learner.scales[k]) for k in DREAMERPRO}
    kl = learner.agent_cfg.kl                   # below the free nats the KL term has no gradient at all
    terms["  kl without free nats"] = (kl_balance(wm.post, wm.prior, kl.balance, 0.0, kl.free_avg)[0], "", None)
    terms["dreamerpro sum"] = (sum(learner.scales[k] * wm.losses[k] for k in DREAMERPRO), "", 1.0)
    for reduction in ("mean", "sum"):
        out = act_losses(learner.act.action, learner.act.transition, *pairs, reduction=reduction)
        terms[f"act -J_A ({reduction})"] = (out["act_action"], reduction, learner.scales["act_action"])
        terms[f"act -J_T ({reduction})"] = (out["act_transition"], reduction, learner.scales["act_transition"])
        terms[f"  of which t_model ({reduction})"] = (out["act_t_model"], reduction, None)
    forward_s = time.perf_counter() - t0
    params = [p for ps in groups.values() for p in ps]
    n_enc = len(groups["encoder"])
    rows, kept = [], {}
    t0 = time.perf_counter()
    for name, (loss, reduction, scale) in terms.items():
        if name.startswith("  of which"):       # the same gradient as its -J_T row; value only
            rows.append({"term": name.strip(), "reduction": reduction, "value": float(loss.detach()), "scale": None,
                         "grad_encoder": None, "grad_rssm": None})
            continue
        grads = torch.autograd.grad(loss, params, retain_graph=True, allow_unused=True) \
            if loss.requires_grad else [None] * len(params)
        if name in ("dreamerpro sum", "act -J_A (mean)", "act -J_T (mean)"):
            kept[name] = [torch.zeros_like(p) if g is None else g.detach().float() for g, p in zip(grads, params)]
        rows.append({"term": name.strip(), "reduction": reduction, "value": float(loss.detach()), "scale": scale,
                     "grad_encoder": _norm(grads[:n_enc]), "grad_rssm": _norm(grads[n_enc:])})
        if args.verbose:
            print(f"{name}: done at {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    ref = next(r for r in rows if r["term"] == "dreamerpro sum")
    for r in rows:
        for g in ("encoder", "rssm"):
            v, base = r[f"grad_{g}"], ref[f"grad_{g}"]
            r[f"ratio_{g}"] = None if v is None or not base else v / base
    a = cfg.agent.act
    act_rows = act_shares(kept["dreamerpro sum"], kept["act -J_A (mean)"], kept["act -J_T (mean)"], n_enc,
                          a.scale_action, a.scale_transition, args.act_scales or [])
    B, T = cfg.train.batch, cfg.train.length
    return {"preset": cfg.preset, "task": cfg.env.task, "data": args.data, "period": cfg.env.mask_period,
            "batch": B, "length": T, "views": 2, "act_pairs": n_pairs, "act_k": cfg.agent.act.num_prototypes,
            "swav_prototypes": cfg.agent.proto.num_prototypes, "seed": args.seed, "torch": torch.__version__,
            "threads": torch.get_num_threads(), "data_s": data_s, "forward_s": forward_s,
            "backward_s": time.perf_counter() - t0, "rows": rows, "warm_up": cfg.agent.proto.warm_up,
            "act_base_weights": {"scale_action": a.scale_action, "scale_transition": a.scale_transition},
            "act_scales": act_rows}


def _dot(xs, ys) -> float:
    return float(sum((x * y).sum() for x, y in zip(xs, ys)))


def act_shares(g_pro: list, g_ja: list, g_jt: list, n_enc: int, w_action: float, w_transition: float,
               scales: list[float]) -> list[dict]:
    """Per agent.act.scale s: ACT's weighted gradient g_A = s (w_action g_ja + w_transition g_jt)
    against the DreamerPro sum's g_P, on the encoder (the first n_enc tensors) and on the RSSM."""
    out = []
    for s in scales:
        row = {"act_scale": float(s)}
        for group, part in (("encoder", slice(0, n_enc)), ("rssm", slice(n_enc, None))):
            gp = g_pro[part]
            ga = [s * (w_action * x + w_transition * y) for x, y in zip(g_ja[part], g_jt[part])]
            total = [x + y for x, y in zip(gp, ga)]
            tt, aa, pp = _dot(total, total), _dot(ga, ga), _dot(gp, gp)
            row[f"grad_{group}"] = aa ** 0.5
            row[f"ratio_{group}"] = (aa / pp) ** 0.5 if pp else None
            row[f"share_{group}"] = _dot(ga, total) / tt if tt else None
            row[f"cos_{group}"] = _dot(ga, gp) / (aa * pp) ** 0.5 if aa and pp else None
            row[f"total_{group}"] = tt ** 0.5
        out.append(row)
    return out


def _fmt(v, spec=".3g") -> str:
    return "-" if v is None else format(v, spec)


def show(result: dict) -> None:
    r = result
    print(f"Loss scale at initialisation: selfdreamer, preset {r['preset']}, {r['task']} ({r['data']} data, "
          f"P={r['period']}), batch {r['batch']} x {r['length']} x 2 views, ACT pairs N={r['act_pairs']}, "
          f"k={r['act_k']}, K={r['swav_prototypes']}; torch {r['torch']}, {r['threads']} CPU threads; "
          f"data {r['data_s']:.0f} s, forward {r['forward_s']:.0f} s, backward {r['backward_s']:.0f} s")
    print_table(["term", "value", "scale", "|grad| encoder", "|grad| rssm", "enc / dreamerpro sum",
                 "rssm / dreamerpro sum"],
                ([x["term"], _fmt(x["value"], ".4g"), _fmt(x["scale"], "g"), _fmt(x["grad_encoder"]),
                  _fmt(x["grad_rssm"]), _fmt(x["ratio_encoder"]), _fmt(x["ratio_rssm"])] for x in r["rows"]))
    mean = next(x for x in r["rows"] if x["term"] == "act -J_T (mean)")
    total = next(x for x in r["rows"] if x["term"] == "act -J_T (sum)")
    if mean["grad_rssm"]:
        print(f"-J_T sum / mean on the RSSM: {total['grad_rssm'] / mean['grad_rssm']:.0f}x "
              f"(N = {r['act_pairs']} pairs); discount: no head (reference DMC: pred_discount False)")
    if r.get("act_scales"):
        show_act_scales(r)


def show_act_scales(r: dict) -> None:
    rows = {x["term"]: x for x in r["rows"]}
    w = r["act_base_weights"]
    print(f"\nACT's gradient share across agent.act.scale (reduction mean; scale_action {w['scale_action']:g}, "
          f"scale_transition {w['scale_transition']:g}): share = <g_ACT, g> / |g|^2 of g = g_DreamerPro + g_ACT")
    print_table(["agent.act.scale", "|g_ACT| encoder", "|g_ACT| rssm", "enc / dreamerpro sum",
                 "rssm / dreamerpro sum", "share encoder", "share rssm", "cos encoder", "cos rssm",
                 "|g| encoder", "|g| rssm"],
                ([f"{x['act_scale']:g}", _fmt(x["grad_encoder"]), _fmt(x["grad_rssm"]), _fmt(x["ratio_encoder"]),
                  _fmt(x["ratio_rssm"]), _fmt(x["share_encoder"], ".3f"), _fmt(x["share_rssm"], ".3f"),
                  _fmt(x["cos_encoder"], ".3f"), _fmt(x["cos_rssm"], ".3f"), _fmt(x["total_encoder"]),
                  _fmt(x["total_rssm"])] for x in r["act_scales"]))
    others = ", ".join(f"{t} {_fmt(rows[t]['ratio_rssm'])}x on the RSSM, {_fmt(rows[t]['ratio_encoder'])}x on "
                       f"the encoder" for t in ("temp", "kl") if t in rows)
    print(f"the other regularisers, as the same ratio to the DreamerPro sum: {others}")


def _scale(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not (value >= 0 and value != float("inf")):
        raise argparse.ArgumentTypeError(f"{text!r} is not a weight (allowed: a finite number >= 0)")
    return value


def parse(argv):
    p = argparse.ArgumentParser(prog="selfdreamer-bench loss-scale", description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="small")
    p.add_argument("--task", default="cheetah_run", help="env.task of the batch (default: cheetah_run)")
    p.add_argument("--data", choices=("env", "synthetic"), default="env",
                   help="env: random-policy episodes of the task, masked and padded; synthetic: noise")
    p.add_argument("--episodes", type=int, default=2, help="episodes the batch's windows come from")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="config overrides")
    p.add_argument("--json", default=None, help="write the result here")
    p.add_argument("--act-scales", nargs="+", type=_scale, default=None, metavar="S",
                   help="also ACT's gradient share at each agent.act.scale S (reduction mean), e.g. 1 10 30 100")
    p.add_argument("--verbose", action="store_true")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse(argv)
    result = run(args)
    show(result)
    write_json(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
