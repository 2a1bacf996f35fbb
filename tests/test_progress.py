"""The cloud's own progress line (cloud/progress.py): a pure function of a stats record, logged at
most every so often from the stats clock, with the ETA to train.steps and the uplink savings."""
import logging
import types

from selfdreamer.cloud.progress import CloudProgress, duration, progress_line, savings

RECORD = {"kind": "stats", "env_step": 12345, "env_steps_per_s": 850.0, "updates": 450, "updates_per_s": 4.12,
          "policy_version": 9, "policy_lag_updates_max": 6.0, "train_return": 31.2, "edges": 2, "edges_seen": 3,
          "bytes_stored": 2.0e6, "downlink_bytes_per_edge": 1.4e6, "uptime_s": 100.0,
          "train_return_policy_version": 8, "loss/model_loss": 1.5}
EDGES = {"edge-1": {"raw_bytes": 44e6, "masked_bytes": 22e6, "wire_bytes": 1.05e6},
         "edge-2": {"raw_bytes": 44e6, "masked_bytes": 22e6, "wire_bytes": 1.05e6}}


def test_the_line_from_a_stats_record():
    line = progress_line(RECORD, total_steps=100_000, edge_counters=EDGES, last_eval=(40.5, 3.1))
    assert line == ("env 12k/100k (12%) 850/s | upd 450 (4.1/s) | policy v9 lag 6 | return 31.2 eval 40.5 ± 3.1 | "
                    "edges 2/3 | up 2.1 MB wire / 88 MB raw (42x) | down 1.4 MB/edge | ETA 1m43s")


def test_missing_numbers_are_left_out():
    assert progress_line({}) == "waiting for statistics"
    line = progress_line({"env_step": 1000, "updates": 0, "updates_per_s": 0.0, "bytes_stored": 5000.0,
                          "train_return": None}, total_steps=10_000, prefill=5000)
    assert line == "env 1.0k/10k (10%) | upd 0 (0.0/s) waiting for prefill 5.0k | up 5.0 kB stored"
    assert "ETA" not in line and "return" not in line          # no rate, no episode yet
    assert progress_line({"env_step": 10_000, "env_steps_per_s": 10.0}, 10_000).endswith("train.steps reached")
    assert progress_line({"env_step": 12_000, "updates": 800, "updates_per_s": 2.0, "limiter_lag": 300.0},
                         10_000).endswith("train.steps reached, 300 updates owed (ETA 2m30s)")
    assert savings({"e": {"raw_bytes": 10.0}}) == (0.0, 0.0)      # an edge without wire bytes adds nothing


def test_duration():
    assert [duration(s) for s in (5, 187, 7500, 3 * 86400 + 4 * 3600)] == ["5s", "3m07s", "2h05m", "3d04h"]


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def test_logged_at_most_every_so_often_with_the_rate_since_the_last_line(caplog):
    clock = Clock()
    prog = CloudProgress(total_steps=100_000, every_s=15.0, clock=clock)
    caplog.set_level(logging.INFO, logger="selfdreamer.cloud.progress")
    rec = dict(RECORD, env_step=0, uptime_s=0.0, train_return=None)
    assert prog.on_stats(rec) is None                       # not yet: the first line comes after every_s
    for t in range(2, 15, 2):
        clock.t = t
        assert prog.on_stats(dict(rec, env_step=100 * t, uptime_s=float(t))) is None
    prog.on_stats(dict(rec, env_step=1400, uptime_s=14.0, train_return=7.0))
    prog.on_eval({"kind": "eval", "eval_return": 9.5, "eval_return_std": 1.5})
    clock.t = 16
    line = prog.on_stats(dict(rec, env_step=1600, uptime_s=16.0, env_steps_per_s=1.0), EDGES)
    assert "env 1.6k/100k (2%) 100/s" in line                # 1600 steps in 16 s, not the window's 1/s
    assert "return 7 eval 9.5 ± 1.5" in line                 # the last ones, though this window had none
    assert "(42x)" in line and "ETA 16m24s" in line
    assert [r.getMessage() for r in caplog.records] == [f"progress: {line}"]
    clock.t = 20
    assert prog.on_stats(dict(rec, env_step=2000, uptime_s=20.0)) is None
    assert prog.on_stats(dict(rec, env_step=2000, uptime_s=20.0), force=True) is not None


def test_the_cloud_server_logs_it_where_it_writes_the_stats_record(caplog):
    """CloudRecorder.publish (what CloudServer.publish_stats calls) with stand-ins: the record goes to
    metrics.jsonl, the line to the log."""
    from selfdreamer.cloud.telemetry.recorder import CloudRecorder
    written, put = [], []
    clock = Clock()
    recorder = CloudRecorder(metrics=types.SimpleNamespace(write=written.append), run={},
                             progress=CloudProgress(100_000, every_s=15.0, clock=clock),
                             transport=types.SimpleNamespace(put=lambda key, payload: put.append(key)), run_id="r")
    caplog.set_level(logging.INFO, logger="selfdreamer.cloud.progress")
    clock.t = 20
    recorder.publish(dict(RECORD), dict(EDGES), ["edge-1"])
    assert written and put == ["selfdreamer/r/stats/cloud"]
    assert any("up 2.1 MB wire / 88 MB raw (42x)" in r.getMessage() for r in caplog.records)


def test_progress_line_says_when_storage_is_full():
    rec = {"env_step": 1000, "updates": 5, "storage_full": 1.0, "storage_free_bytes": 3_000_000.0}
    assert "STORAGE FULL, ingest paused (" in progress_line(rec)
    assert "STORAGE" not in progress_line(dict(rec, storage_full=0.0))
