"""Pure loss functions: action cross-entropies, SmoothAP and L_cgc, saliency KL."""

from cpjax.losses.action import (
    NUM_ROT_BINS,
    ActionLogits,
    ActionTargets,
    action_loss,
    class_cross_entropy,
    soft_cross_entropy,
)
from cpjax.losses.saliency import normalize_maps, saliency_kl
from cpjax.losses.smoothap import APResult, cgc_loss, cycle_ap, loss_of_pairs, smooth_ap
from cpjax.render.heatmap import gaussian_heatmap  # the translation targets these losses take

__all__ = [
    "NUM_ROT_BINS",
    "APResult",
    "ActionLogits",
    "ActionTargets",
    "action_loss",
    "cgc_loss",
    "cycle_ap",
    "class_cross_entropy",
    "gaussian_heatmap",
    "loss_of_pairs",
    "normalize_maps",
    "saliency_kl",
    "smooth_ap",
    "soft_cross_entropy",
]
