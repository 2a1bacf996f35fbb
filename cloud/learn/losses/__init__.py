"""World-model losses: DreamerPro's prototypes, SelfDreamer's ACT, KL balancing, and the baselines.

See README.md in this folder for the ACT choices (k, scales, how the paper's sums became means)."""
from .act import DualPrototypes, act_losses, transition_pairs
from .dreamer import ConvDecoder, image_loss
from .dreamerpro import PrototypeHead, proto_losses, sinkhorn
from .kl import kl_balance
from .tpc import tpc_losses

__all__ = ["ConvDecoder", "DualPrototypes", "PrototypeHead", "act_losses", "image_loss",
           "kl_balance", "proto_losses", "sinkhorn", "tpc_losses", "transition_pairs"]
