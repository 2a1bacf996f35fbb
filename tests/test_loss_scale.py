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
    assert result["act_pairs"] == 2 * result["batch"] * (result["length"] - 1)
    assert rows["swav"]["grad_rssm"] == 0 and rows["act -J_A (sum)"]["grad_rssm"] == 0   # routing
    mean, total = rows["act -J_T (mean)"], rows["act -J_T (sum)"]
    for group in ("encoder", "rssm"):
        assert total[f"grad_{group}"] == pytest.approx(result["act_pairs"] * mean[f"grad_{group}"], rel=1e-4)
    assert rows["of which t_model (sum)"]["value"] == pytest.approx(
        result["act_pairs"] * rows["of which t_model (mean)"]["value"], rel=1e-5)
