"""protocol/masking.py: the one masking rule that the edge, the wire checks and the replay share."""
import numpy as np
import pytest

from selfdreamer.protocol.masking import check_masking, is_kept, kept_slot, kept_steps, next_kept


def brute_kept(first, count, period, phase):
    return [i for i in range(first, first + count) if (i - phase) % period == 0]


@pytest.mark.parametrize("period,phase", [(p, f) for p in (1, 2, 3, 7) for f in (0, 1, 2) if f < p])
def test_the_functions_agree_with_the_rule(period, phase):
    for first in range(0, 12):
        for count in range(0, 15):
            got = kept_steps(first, count, period, phase)
            assert got.dtype == np.int32 and got.tolist() == brute_kept(first, count, period, phase)
    steps = np.arange(40)
    assert is_kept(steps, period, phase).tolist() == [bool(is_kept(int(i), period, phase)) for i in steps]
    for i in range(40):
        nxt = next_kept(i, period, phase)
        assert nxt >= i and is_kept(nxt, period, phase)
        assert not any(is_kept(j, period, phase) for j in range(i, nxt))


@pytest.mark.parametrize("period,phase", [(1, 0), (2, 0), (3, 0), (3, 1), (4, 3)])
def test_kept_slot_points_at_the_last_kept_frame(period, phase):
    kept = kept_steps(0, 30, period, phase)                     # an episode's kept steps, slot order
    steps = np.arange(phase, 30)
    slots = kept_slot(steps, period, phase)
    for i, slot in zip(steps, slots):
        assert kept[slot] == max(k for k in kept if k <= i)
    assert kept_slot(kept, period, phase).tolist() == list(range(len(kept)))   # a kept step is its own
    if phase:
        assert kept_slot(phase - 1, period, phase) < 0                           # before the first kept


def test_examples():
    assert kept_steps(0, 10, 3).tolist() == [0, 3, 6, 9]
    assert kept_steps(4, 5, 3).tolist() == [6]
    assert kept_steps(5, 0, 2).tolist() == []
    assert [next_kept(i, 3) for i in range(5)] == [0, 3, 3, 3, 6]
    assert [int(kept_slot(i, 2)) for i in range(6)] == [0, 0, 1, 1, 2, 2]
    assert is_kept(0, 5) and not is_kept(0, 5, 1) and is_kept(1, 5, 1)


def test_producers_accept_phase_zero_only():
    check_masking(1, 0)
    check_masking(np.int64(4))
    for period in (0, -1, 2.0, True, "2"):
        with pytest.raises(ValueError, match="env.mask_period"):
            check_masking(period, 0)
    with pytest.raises(ValueError, match="env.mask_phase"):
        check_masking(3, 1)
