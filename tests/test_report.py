"""The static report (deploy/report.py) of a cloud-only logdir (the edges ran elsewhere: only the
cloud's metrics.jsonl), and what it draws as a return: only returns, with the eval std band."""
import json

from selfdreamer.deploy.report import figure, load, write_report

T0 = 1_700_000_000.0


def cloud_metrics(path, n=60, evals_every=10):
    """A metrics.jsonl as cloud/server.py writes it: stats records and eval records. The policy
    versions are large (1000+) next to returns of 10..40, so one on a return axis would show."""
    with open(path, "w") as fh:
        for i in range(n):
            fh.write(json.dumps({
                "time": T0 + 2 * i, "kind": "stats", "env_step": 500 * i, "policy_steps": 250 * i, "updates": 40 * i,
                "policy_version": 1000 + i, "train_return": 10.0 + i / 2 if i % 3 else None,
                "train_return_policy_version": 1000 + i - 1, "train_episodes": 1 if i % 3 else 0,
                "bytes_stored": 5e4 * i, "bytes_received": 5.2e4 * i, "uplink_bytes_per_edge": 2.5e4 * i,
                "downlink_bytes_per_edge": 1e4 * i, "edges": 2, "edges_seen": 2, "updates_per_s": 20.0,
                "loss/model_loss": 2.0 / (1 + i), "loss/kl_loss": 1.0, "loss/grad_norm": 50.0}) + "\n")
            if i % evals_every == evals_every - 1:
                fh.write(json.dumps({
                    "time": T0 + 2 * i + 1, "kind": "eval", "env_step": 500 * i + 100, "updates": 40 * i,
                    "eval_request": i, "eval_env_step": 500 * i, "eval_policy_version": 1000 + i,
                    "eval_return": 20.0 + i / 3, "eval_return_std": 2.0, "eval_episodes": 4,
                    "eval_returns": [18.0, 22.0, 18.0, 22.0], "eval_partial": False}) + "\n")
        fh.write('{"time": 17, "kind": "sta')                     # torn by a crash


def axis(fig, title):
    return next(ax for ax in fig.axes if ax.get_title() == title)


def return_values(ax):
    ys = [y for line in ax.get_lines() for y in line.get_ydata()]
    for coll in ax.collections:                                 # the band
        for path in coll.get_paths():
            ys += list(path.vertices[:, 1])
    return ys


def test_report_of_a_cloud_only_logdir(tmp_path):
    cloud_metrics(tmp_path / "metrics.jsonl")
    html_path, png = write_report(tmp_path)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    page = html_path.read_text()
    assert "0 edges, 0 edge reports, 0 cloud reports, 66 metrics records" in page
    assert "no stats.jsonl: the edges ran elsewhere" in page
    assert "Cloud counters at the end (metrics.jsonl)" in page and "policy_version: 1.1k" in page

    fig = figure(load(tmp_path))
    labels = {ax.get_title(): [line.get_label() for line in ax.get_lines()] for ax in fig.axes}
    assert labels["Returns against env steps"] == ["train (cloud mean)", "eval (mean)"]
    assert labels["Policy version and learner updates"] == ["cloud policy version"]
    assert "cloud: chunks stored (wire)" in labels["Uplink: raw vs on the wire (cumulative)"]
    assert labels["Downlink weights vs uplink wire (cumulative)"] == ["weights sent per edge", "uplink stored per edge"]
    assert labels["Losses"] == ["model_loss", "kl_loss"]              # objectives only, not grad_norm
    savings = axis(fig, "Savings factor raw / wire")
    assert "the edges count raw bytes" in savings.texts[0].get_text()


def test_a_policy_version_is_never_drawn_as_a_return(tmp_path):
    cloud_metrics(tmp_path / "metrics.jsonl")
    ax = axis(figure(load(tmp_path)), "Returns against env steps")
    ys = return_values(ax)
    assert ys and max(ys) <= 20.0 + 59 / 3 + 2.0 + 1e-9, max(ys)    # returns 10..40 (+ std), versions 1000+
    assert not any("version" in line.get_label() or "std" == line.get_label() for line in ax.get_lines())
    # the eval band: mean ± eval_return_std at eval_env_step
    (band,) = ax.collections
    ys = band.get_paths()[0].vertices[:, 1]
    xs = band.get_paths()[0].vertices[:, 0]
    assert min(xs) == 500 * 9 and max(xs) == 500 * 59
    assert abs(min(ys) - (20.0 + 9 / 3 - 2.0)) < 1e-9 and abs(max(ys) - (20.0 + 59 / 3 + 2.0)) < 1e-9


def test_edge_rows_give_the_eval_band_when_the_cloud_has_no_eval_record(tmp_path):
    """A launcher's logdir: stats.jsonl (edges' eval rows at the cloud's step) and no eval record."""
    with open(tmp_path / "stats.jsonl", "w") as fh:
        for i in range(1, 6):
            for eid, ret in (("edge-1", 10.0), ("edge-2", 14.0)):
                fh.write(json.dumps({"kind": "edge", "edge_id": eid, "time": T0 + i, "counters": {
                    "steps": 100.0 * i, "raw_bytes": 1e5 * i, "wire_bytes": 2.5e3 * i, "policy_version": 1000 + i},
                    "returns": [[100 * i, 5.0, 1000 + i, 0], [200, ret, 1000, 1]]}) + "\n")
            fh.write(json.dumps({"kind": "cloud", "time": T0 + i, "counters": {"updates": 10.0 * i,
                     "policy_version": 1000 + i}, "losses": {"model_loss": 1.0}, "edges": ["edge-1"]}) + "\n")
    ax = axis(figure(load(tmp_path)), "Returns against env steps")
    assert max(return_values(ax)) <= 14.0
    (band,) = ax.collections
    ys = band.get_paths()[0].vertices[:, 1]
    assert min(ys) == 10.0 and max(ys) == 14.0                       # mean 12 ± std 2 of the two edges
