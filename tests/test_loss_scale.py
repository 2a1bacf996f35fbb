"""`selfdreamer-bench loss-scale`: the table's rows and the sum/mean relation of ACT's J_T."""
import json

import pytest

from selfdreamer.benchmarks import cli


@pytest.mark.parametrize("data", ["synthetic", "env"])
def test_loss_scale_runs_and_sum_is_n_times_mean(tmp_path, capsys, data):
    out = tmp_path / "scale.json"
    assert cli.main(["loss-scale", "--preset", "debug", "--data", data, "--episodes", "1",
                     "--set", "env.time_limit=40", "env.render=fast", "--json", str(out)]) == 0
    assert "|grad| rssm" in capsys.readouterr().out
    result = json.loads(out.read_text())
    rows = {r["term"]: r for r in result["rows"]}
    assert {"swav", "temp", "kl", "reward", "dreamerpro sum", "act -J_T (mean)", "act -J_T (sum)"} <= set(rows)
    assert result["act_pairs"] == 2 * result["batch"] * (result["length"] - 1 - result["warm_up"])   # the learner's pairs
    assert result["warm_up"] == 1 and result["act_scales"] == []
    assert rows["swav"]["grad_rssm"] == 0 and rows["act -J_A (sum)"]["grad_rssm"] == 0   # routing
    mean, total = rows["act -J_T (mean)"], rows["act -J_T (sum)"]
    for group in ("encoder", "rssm"):
        assert total[f"grad_{group}"] == pytest.approx(result["act_pairs"] * mean[f"grad_{group}"], rel=1e-4)
    assert rows["of which t_model (sum)"]["value"] == pytest.approx(
        result["act_pairs"] * rows["of which t_model (mean)"]["value"], rel=1e-5)


def test_act_scales_report_acts_share_linear_in_the_scale(tmp_path, capsys):
    out = tmp_path / "act.json"
    assert cli.main(["loss-scale", "--preset", "debug", "--data", "synthetic", "--act-scales", "0", "1", "10",
                     "--set", "env.render=fast", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "ACT's gradient share across agent.act.scale" in text and "share rssm" in text
    result = json.loads(out.read_text())
    rows = {r["term"]: r for r in result["rows"]}
    zero, one, ten = result["act_scales"]
    assert [r["act_scale"] for r in (zero, one, ten)] == [0.0, 1.0, 10.0]
    assert zero["grad_rssm"] == 0 and zero["share_rssm"] == 0
    assert zero["total_rssm"] == pytest.approx(rows["dreamerpro sum"]["grad_rssm"], rel=1e-5)
    # scale 1 is the -J_T (mean) row; ACT's gradient is linear in the scale, its share grows towards 1
    assert one["grad_rssm"] == pytest.approx(rows["act -J_T (mean)"]["grad_rssm"], rel=1e-5)
    assert ten["grad_rssm"] == pytest.approx(10 * one["grad_rssm"], rel=1e-5)
    assert ten["ratio_encoder"] == pytest.approx(10 * one["ratio_encoder"], rel=1e-5)
    assert zero["cos_rssm"] is None and one["cos_rssm"] == pytest.approx(ten["cos_rssm"], rel=1e-4, abs=1e-6)
    for r in (one, ten):           # share = <g_A, g_P + g_A> / |g_P + g_A|^2, from the norms and the cosine
        for g in ("encoder", "rssm"):
            a, p, c, t = r[f"grad_{g}"], rows["dreamerpro sum"][f"grad_{g}"], r[f"cos_{g}"], r[f"total_{g}"]
            assert t ** 2 == pytest.approx(p * p + 2 * a * p * c + a * a, rel=1e-4)
            assert r[f"share_{g}"] == pytest.approx((a * a + a * p * c) / t ** 2, rel=1e-4, abs=1e-7)


@pytest.mark.parametrize("bad", ["-1", "nan", "inf", "x"])
def test_act_scales_refuse_what_is_not_a_weight(bad, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["loss-scale", "--preset", "debug", "--data", "synthetic", "--act-scales", bad])
    assert exc.value.code == 2 and "is not a weight (allowed: a finite number >= 0)" in capsys.readouterr().err
