"""The model's networks in one import: `from selfdreamer.common.nets import ConvEncoder, RSSM, ...`.

Each concept lives in its own module (encoder, rssm, heads, dists, layers); this file only gathers
them. common/ holds nn.Modules only: no optimiser, no loss, no global config.
"""
from .dists import TanhNormal, diag_gaussian_kl, gaussian_std, unit_normal_nll
from .encoder import ConvEncoder, preprocess_image
from .heads import MLP, Actor
from .layers import dense, conv, deconv, get_act, keras_init_, l2_normalize
from .rssm import RSSM, LayerNormGRUCell, State, map_state

__all__ = [
    "Actor", "ConvEncoder", "LayerNormGRUCell", "MLP", "RSSM", "State", "TanhNormal", "conv",
    "deconv", "dense", "diag_gaussian_kl", "gaussian_std", "get_act", "keras_init_", "l2_normalize",
    "map_state", "preprocess_image", "unit_normal_nll",
]
