"""The instruction encoder: a word tokenizer over a given vocabulary and a small transformer.

RVT-2 feeds CLIP's token features (77 x 512); CLIP's weights cannot be downloaded here, so the
instruction is tokenised into words and encoded by a transformer trained with the policy.

The vocabulary is a word list passed in (`cpjax.sim.tasks.vocabulary()`: every registered
task's words, registration order); a checkpoint stores the one it was trained with and is
evaluated with it, so the ids it learnt stay its own whatever tasks are added later. Id 0 is
padding, 1 an unknown word.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cpjax.nets import layers
from cpjax.schema import words

PAD, UNKNOWN = 0, 1


def tokenize(texts: list[str], length: int, vocab_size: int, vocab: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Token ids int32 [N, length] and a validity mask bool [N, length].

    vocab: the word list; word i gets id i + 2, a word not in it
    UNKNOWN. ValueError if the vocabulary does not fit `vocab_size` ids or an instruction has
    more than `length` words (truncating would silently change the task).
    """
    if len(vocab) + 2 > vocab_size:
        raise ValueError(f"the task vocabulary has {len(vocab)} words; net.text_vocab={vocab_size} must be >= {len(vocab) + 2}")
    index = {w: i + 2 for i, w in enumerate(vocab)}
    ids = np.zeros((len(texts), length), np.int32)
    for i, t in enumerate(texts):
        w = [index.get(x, UNKNOWN) for x in words(t)]
        if len(w) > length:
            raise ValueError(f"instruction {t!r} has {len(w)} words; net.text_len={length} is too short for it")
        ids[i, : len(w)] = w
    return ids, ids != PAD


class TextParams(NamedTuple):
    embed: jax.Array  # [vocab, D]
    pos: jax.Array  # [length, D]
    blocks: layers.Block  # stacked [depth, ...]
    norm: layers.Norm


def init_text(key: jax.Array, vocab: int, length: int, width: int, depth: int, heads: int) -> TextParams:
    k1, k2, k3 = jax.random.split(key, 3)
    return TextParams(
        embed=0.02 * jax.random.normal(k1, (vocab, width), jnp.float32),
        pos=0.02 * jax.random.normal(k2, (length, width), jnp.float32),
        blocks=layers.init_blocks(k3, depth, width, heads, width // heads),
        norm=layers.init_norm(width),
    )


def encode_text(p: TextParams, ids: jax.Array, mask: jax.Array, heads: int, dtype=jnp.float32,
                impl: str = "xla") -> jax.Array:
    """Token features [B, L, D] of token ids [B, L] (padding, after the valid tokens, masked out
    of the attention). impl: the attention implementation (`layers.attention_impl`)."""
    # Valid tokens come first (`tokenize` pads at the end); an empty instruction still attends
    # to its first token.
    kv_len = jnp.maximum(jnp.sum(mask, axis=-1, dtype=jnp.int32), 1)
    x = (p.embed[ids] + p.pos[None]).astype(dtype)
    x = layers.blocks(layers.cast(p.blocks, dtype), x, heads, kv_len=kv_len, impl=impl)
    return layers.layer_norm(p.norm, x)
