"""selfdreamer-train's stop signals (issue 21, part 4): SIGTERM like Ctrl-C, SIGINT left alone when
the process was started with it ignored (`nohup ... &`), the caller's handlers given back."""
import os
import signal
import threading
import time

from selfdreamer.deploy import single


def _wait(event, timeout=2.0):
    end = time.monotonic() + timeout
    while not event.is_set() and time.monotonic() < end:
        time.sleep(0.01)
    return event.is_set()


def test_sigterm_and_sigint_ask_for_a_stop_and_the_handlers_come_back():
    before = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    stop = threading.Event()
    previous = single.stop_on_signals(stop)
    try:
        assert set(previous) == {signal.SIGTERM, signal.SIGINT}
        os.kill(os.getpid(), signal.SIGTERM)
        assert _wait(stop)
        stop.clear()
        os.kill(os.getpid(), signal.SIGINT)                 # Ctrl-C: the same clean stop, no KeyboardInterrupt
        assert _wait(stop)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    assert {s: signal.getsignal(s) for s in before} == before


def test_an_ignored_sigint_stays_ignored():
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)        # as a shell's background job starts us
    try:
        stop = threading.Event()
        previous = single.stop_on_signals(stop)
        assert set(previous) == {signal.SIGTERM} and signal.getsignal(signal.SIGINT) is signal.SIG_IGN
        signal.signal(signal.SIGTERM, previous[signal.SIGTERM])
    finally:
        signal.signal(signal.SIGINT, old)


def test_a_stop_before_the_first_episode_saves_a_checkpoint_and_raises(tmp_path):
    from test_single import tiny
    from selfdreamer.cloud.checkpoint import load_checkpoint
    stop = threading.Event()
    stop.set()
    try:
        single.train(tiny(80), str(tmp_path / "run"), echo=False, stop=stop)
        raised = False
    except single.Stopped:
        raised = True
    assert raised and isinstance(single.Stopped(), KeyboardInterrupt)
    _, meta = load_checkpoint(os.path.join(tmp_path, "run", "checkpoint.pt"))
    assert meta["env_steps"] == 0 and meta["updates"] == 0
    summary = single.train(tiny(80), str(tmp_path / "run"), echo=False)      # resumes and finishes
    assert summary["env_step"] == 80 and summary["resumed"]
