"""Learning: the Learner and what it is made of (see learner.py for one update top to bottom).

    from selfdreamer.cloud.learn import Learner
    learner = Learner.of(cfg, action_dim, device="cpu", seed=0)
    metrics = learner.update(batch)

| module | what |
|---|---|
| `learner.py` | the Learner: construction, its RNG, device transfer, the update's order, state_dict |
| `algos.py` | one object per `agent.algo`: its modules, loss terms, scales and in-place bookkeeping |
| `step.py` | `train.compile` (off, scan, step) and `train.cuda_graphs`: how the gradients are run |
| `batch.py` | the batch contract: checks, pinned non-blocking transfer, synthetic batches |
| `behavior.py` | imagination, lambda returns, the actor and critic losses |
| `optim.py` | the reference's Adam + global-norm clip + decay (foreach) |
| `augment.py` | DreamerPro's random shift |
| `losses/` | the world-model loss math (README.md there: ACT's choices) |
"""
from .learner import Learner, ModelPass

__all__ = ["Learner", "ModelPass"]
