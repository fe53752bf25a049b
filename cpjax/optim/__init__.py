"""Optimizers written here in optax's shape (no Optax): LAMB with 32-bit or 8-bit block-wise
moments, a warm-up + cosine schedule, and global-norm clipping."""

from cpjax.optim.base import Optimizer, all_finite, apply_updates, chain, global_norm, tree_bytes
from cpjax.optim.lamb import LambState, is_quantized, lamb, lamb_8bit
from cpjax.optim.quant import (
    SIGNED_CODE,
    UNSIGNED_CODE,
    CodeMap,
    Quantized,
    dequantize_blockwise,
    dynamic_code_map,
    make_code_map,
    quantize_blockwise,
)
from cpjax.optim.clip import clip_by_global_norm, clip_grads_by_global_norm
from cpjax.optim.schedule import warmup_cosine

__all__ = [
    "SIGNED_CODE",
    "UNSIGNED_CODE",
    "CodeMap",
    "LambState",
    "Optimizer",
    "Quantized",
    "all_finite",
    "apply_updates",
    "chain",
    "clip_by_global_norm",
    "clip_grads_by_global_norm",
    "dequantize_blockwise",
    "dynamic_code_map",
    "global_norm",
    "is_quantized",
    "lamb",
    "lamb_8bit",
    "make_code_map",
    "quantize_blockwise",
    "tree_bytes",
    "warmup_cosine",
]
