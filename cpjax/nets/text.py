"""The instruction encoder: a word tokenizer over the task vocabulary and a small transformer.

RVT-2 feeds CLIP's token features (77 x 512); CLIP's weights cannot be downloaded here, so the
instruction is tokenised into words and encoded by a transformer trained with the policy.

The vocabulary is every word of every registered task's instructions (all variations), in
order of first appearance with the tasks in registration order: registering a task only
appends words, so the ids a checkpoint learnt stay valid (checkpoints store the vocabulary
they were trained with and `cpjax.train.checkpoint` checks it). Id 0 is padding, 1 an
unknown word.
"""

from __future__ import annotations

import functools
import re
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cpjax.nets import layers

PAD, UNKNOWN = 0, 1


def words(text: str) -> list[str]:
    """Lower-cased words and numbers of an instruction ("push the red button, then ...")."""
    return re.findall(r"[a-z0-9]+", text.lower())


@functools.lru_cache(maxsize=1)
def task_vocabulary() -> tuple[str, ...]:
    """The words of every registered task's instructions, first appearance first."""
    from cpjax.sim.tasks import TASKS

    seen: dict[str, None] = {}
    for task in TASKS.values():
        for v in range(task.n_variations):
            for w in words(task.instruction(v)):
                seen.setdefault(w, None)
    return tuple(seen)


def tokenize(texts: list[str], length: int, vocab_size: int,
             vocab: tuple[str, ...] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Token ids int32 [N, length] and a validity mask bool [N, length].

    vocab: the word list (default `task_vocabulary()`); word i gets id i + 2, a word not in it
    UNKNOWN. ValueError if the vocabulary does not fit `vocab_size` ids or an instruction has
    more than `length` words (truncating would silently change the task).
    """
    vocab = task_vocabulary() if vocab is None else vocab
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
