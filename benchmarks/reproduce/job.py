"""One run of a table as a cluster job: `CellJob(run, opts)`, the small picklable callable that
submitit runs (cluster.py submits one per run, as one job array).

The job runs what the local runner runs for that run, `runner.execute` (`selfdreamer-train` on the
run's folder, or with --distributed the cloud and its edges), as child processes, and writes
done.json the same way. Its run folder holds all the state, so a job started again (requeued,
resubmitted) simply continues from the last checkpoint there; a job whose run is already done
(a requeue after it reached its budget) returns at once.

Signals, as Slurm sends them to the job (submitit's job process):
- SIGTERM (`scancel`, a preemption, the end of the time limit): passed on to the run's processes
  as SIGTERM, their clean stop: each checkpoints at its next clean point and exits 130; the job
  then ends failed ("stopped"), and a resubmission (the same `reproduce` command) continues it;
- SIGUSR2 (submitit's `--signal=USR2@90`: Slurm's warning 90 s before the time limit, and on a
  preemption where the cluster sends the job's signal): submitit's handler calls `checkpoint()`,
  which stops the run the same way, waits for it to exit (STOP_GRACE_S, then SIGKILL), and returns
  a fresh CellJob of the same run, which submitit requeues (`scontrol requeue`; the local executor
  starts the job again): the requeued job continues from the folder.
The run's processes start with SIGUSR2 blocked: Slurm may signal every process of a job step, and
for `selfdreamer-train` SIGUSR2's default action would be to die without a checkpoint.
"""
from __future__ import annotations

import signal
import sys
import threading

import submitit

from .distributed import Ports
from .options import Options, run_children
from .plan import Run
from .runner import execute, folder, log_tail, read_done

STOP_GRACE_S = 60.0      # for the run's checkpoint after a stop; submitit's USR2 comes 90 s before the limit


class RunFailed(RuntimeError):
    """The run's program exited short of its budget (or was stopped); its folder holds what it saved."""


class CellJob(submitit.helpers.Checkpointable):
    """Runs `run` (a plan.Run) with `opts` (its out folder absolute) in the job's process."""

    def __init__(self, run: Run, opts: Options, grace_s: float = STOP_GRACE_S):
        self.run, self.opts, self.grace_s = run, opts, grace_s
        self._children = None
        self._worker: threading.Thread | None = None

    def __getstate__(self) -> dict:              # what a (re)submission pickles: the run, not the processes
        return {"run": self.run, "opts": self.opts, "grace_s": self.grace_s}

    def __setstate__(self, state: dict) -> None:
        self.__init__(**state)

    def __repr__(self) -> str:
        return f"CellJob({self.run.name} -> {folder(self.run, self.opts)})"

    def __call__(self) -> dict:
        children = self._children = run_children()
        result: dict = {}

        def work() -> None:
            signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGUSR2})    # inherited by the run's processes
            try:
                result["outcome"] = execute(self.run, self.opts, children,
                                            Ports() if self.opts.mode == "distributed" else None)
            except BaseException as exc:         # noqa: BLE001 - re-raised in the job's main thread
                result["error"] = exc

        self._worker = threading.Thread(target=work, name=f"run {self.run.name}", daemon=True)
        previous = signal.signal(signal.SIGTERM, self._on_sigterm)
        self._say(f"{self.run.name} -> {folder(self.run, self.opts)}")
        self._worker.start()
        try:
            while self._worker.is_alive():       # signal handlers run in this (the main) thread meanwhile
                self._worker.join(0.5)
        except KeyboardInterrupt:                # SIGINT (the local executor's cancel): the same clean stop
            self._stop_run()
            raise
        finally:
            signal.signal(signal.SIGTERM, previous)
        if "error" in result:
            raise result["error"]
        out = result["outcome"]
        path = folder(self.run, self.opts)
        if out.ok:
            done = read_done(path) or {}
            self._say(f"{self.run.name}: done ({done.get('env_steps')} env steps)"
                      + (" before this job" if out.rc is None else f" in {out.wall_s:.0f} s"))
            return {"run": self.run.name, "status": "done", "env_steps": done.get("env_steps"), "run_dir": path}
        how = "stopped (SIGTERM)" if children.stopping.is_set() else "failed"
        raise RunFailed(f"{self.run.name}: {how}, exit {out.rc}; its folder {path} keeps what it saved, and "
                        f"the same reproduce command resubmits it. Last lines of run.log:\n{log_tail(self.run, self.opts)}")

    def checkpoint(self, *args, **kwargs) -> submitit.helpers.DelayedSubmission:
        """submitit's SIGUSR2 handler (preemption, time limit): stop the run cleanly (it checkpoints
        in its folder), then hand submitit this run again to requeue."""
        self._say(f"{self.run.name}: SIGUSR2 (preempted or at its time limit): stopping the run for a requeue")
        self._stop_run()
        return submitit.helpers.DelayedSubmission(type(self)(self.run, self.opts, self.grace_s))

    def _on_sigterm(self, signum, frame) -> None:
        self._say(f"{self.run.name}: SIGTERM: stopping the run (it checkpoints and exits 130)")
        if self._children is not None and not self._children.stopping.is_set():
            self._children.interrupt()

    def _stop_run(self) -> None:
        if self._children is None:
            return
        if not self._children.stopping.is_set():  # SIGTERM to each of the run's processes, once; and
            self._children.interrupt()            # `stopping`: a run not started yet does not start
        if self._worker is None or not self._worker.is_alive():
            return
        self._worker.join(self.grace_s)
        if self._worker.is_alive():
            self._say(f"{self.run.name}: no exit within {self.grace_s:g} s: killed (it resumes from its last "
                      f"periodic checkpoint)")
            self._children.close()
            self._worker.join(10.0)

    @staticmethod
    def _say(text: str) -> None:
        print(f"[reproduce job] {text}", file=sys.stderr, flush=True)
