"""Block-wise 8-bit quantisation through a dynamic code map (8-bit optimizer states).

The idea is that of Dettmers et al. (2022), "8-bit optimizers via block-wise quantization":
split a tensor into blocks, divide each block by its absolute maximum, and round every
normalised value in [-1, 1] to the nearest entry of a fixed, non-uniform code map. The map is
*dynamic*: like a float, it spends codes on many decades of magnitude (so the small entries of
an Adam moment keep a relative precision) and has more linear steps in the upper decades, where
most of the mass of a block sits. Written from that description, not from bitsandbytes' code.

Our code maps (built once, in NumPy, sorted ascending):
- unsigned (second moment): 0, then decades 10^-d for d = 0..7 with 2^(7-d) linear steps each,
  the values 10^-d * (0.1 + 0.9 k / n_d), k = 1..n_d. 1 + 255 = 256 codes, from 1e-7 to 1.
- signed (first moment): 0 and +/- decades d = 0..6 with 2^(6-d) steps each: 1 + 2 * 127 =
  255 codes (zero and +/-1 exact, symmetric, so one of the 256 byte values stays unused).

Both contain 1.0, so the element that sets a block's absmax is stored exactly. The largest
rounding error is half the widest gap (in the top decade): 0.9 / 64 / 2 = 0.00703 of the block
absmax for the signed map and 0.9 / 128 / 2 = 0.00352 for the unsigned one.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True, eq=False)  # static config, not a pytree; hashed by id
class CodeMap:
    """A dynamic code map: its sorted values and the decade layout that generated them."""

    values: np.ndarray  # float32 [<= 256], sorted ascending
    signed: bool
    num_decades: int  # decades 10^0 .. 10^-(num_decades - 1)
    top_steps: int  # linear steps in the top decade; decade d has top_steps / 2^d


def _decade_magnitudes(num_decades: int, top_steps: int) -> np.ndarray:
    """Positive code values, ascending: decade d (scale 10^-d) gets top_steps / 2^d steps."""
    mags = []
    for d in range(num_decades):
        n = top_steps >> d
        k = np.arange(1, n + 1, dtype=np.float64)
        mags.append(10.0**-d * (0.1 + 0.9 * k / n))
    return np.sort(np.concatenate(mags))


def make_code_map(signed: bool) -> CodeMap:
    """The signed (255 values in [-1, 1]) or unsigned (256 in [0, 1]) dynamic code map."""
    if signed:
        num_decades, top_steps = 7, 64  # 127 magnitudes, 1e-6 .. 1
        mags = _decade_magnitudes(num_decades, top_steps)
        values = np.concatenate([-mags[::-1], [0.0], mags])
    else:
        num_decades, top_steps = 8, 128  # 255 magnitudes, 1e-7 .. 1
        mags = _decade_magnitudes(num_decades, top_steps)
        values = np.concatenate([[0.0], mags])
    assert values.size <= 256 and np.all(np.diff(values) > 0)
    return CodeMap(values.astype(np.float32), signed, num_decades, top_steps)


def dynamic_code_map(signed: bool) -> np.ndarray:
    """The sorted values of the signed or unsigned code map (float32 NumPy array)."""
    return make_code_map(signed).values


SIGNED_CODE = make_code_map(signed=True)
UNSIGNED_CODE = make_code_map(signed=False)


class Quantized(NamedTuple):
    """A tensor stored block-wise in 8 bits. The original shape is the param's (static)."""

    codes: jax.Array  # uint8 [num_blocks, block_size], indices into the code map
    absmax: jax.Array  # float32 [num_blocks], each block's scale


def _encode(normed: jax.Array, code: CodeMap) -> jax.Array:
    """Index of the nearest code to each value in [-1, 1], by arithmetic instead of a search.

    Decade d spans [10^-(d+1), 10^-d] and its codes, together with the top code of decade
    d+1 (= 10^-(d+1)), form a uniform grid 10^-d (0.1 + 0.9 k / n_d), k = 0..n_d. So the
    nearest code is the nearest grid point of the value's decade: k = round(...). This is all
    elementwise (XLA fuses it), much faster than a binary search over the table. Below the
    smallest code the grid's k = 0 point is not a code and the value rounds to 0.
    """
    a = jnp.abs(normed)
    last = code.num_decades - 1
    # The decade d, its 10^d and its n_d, by comparisons (cheaper than log10/pow per element;
    # the thresholds are nested, so the last one passed wins).
    scale = jnp.ones_like(a)
    n_d = jnp.full(a.shape, float(code.top_steps), a.dtype)
    for e in range(1, last + 1):
        below = a < 10.0**-e
        scale = jnp.where(below, 10.0**e, scale)
        n_d = jnp.where(below, float(code.top_steps >> e), n_d)
    k = jnp.clip(jnp.round((a * scale - 0.1) * n_d / 0.9), 0, n_d)
    # Magnitudes are stored smallest decade first: decade d starts after the n_d - n_last
    # codes of the decades below it; k = 0 is the previous code (or zero, from -1).
    mag = (n_d - (code.top_steps >> last) + k - 1).astype(jnp.int32)  # -1 = zero
    if code.signed:
        zero = (code.values.size - 1) // 2
        return zero + jnp.where(normed < 0, -1, 1) * (mag + 1)
    idx = mag + 1
    # Unsigned: keep strictly positive values off the zero code (see quantize_blockwise).
    return jnp.where(a > 0, jnp.maximum(idx, 1), idx)


def quantize_blockwise(x: jax.Array, code: CodeMap, block_size: int = 256) -> Quantized:
    """Quantise x (any shape) block-wise with a dynamic code map.

    The flattened tensor is zero-padded to a whole number of blocks. Each value is rounded to
    the nearest code of x / absmax(block), except that for the unsigned map a positive value
    never rounds down to zero (it takes the smallest positive code instead): the second moment
    sits under a square root in a denominator, and a zero there would turn a tiny first moment
    into an update of size m / eps.
    """
    flat = x.reshape(-1).astype(jnp.float32)
    num_blocks = -(-flat.size // block_size)
    flat = jnp.pad(flat, (0, num_blocks * block_size - flat.size))
    blocks = flat.reshape(num_blocks, block_size)  # [NB, B]
    absmax = jnp.max(jnp.abs(blocks), axis=1)  # [NB]
    normed = blocks / jnp.where(absmax > 0, absmax, 1.0)[:, None]
    return Quantized(codes=_encode(normed, code).astype(jnp.uint8), absmax=absmax)


def dequantize_blockwise(q: Quantized, code: CodeMap, shape: tuple[int, ...]) -> jax.Array:
    """Inverse of `quantize_blockwise`: values[codes] * absmax, unpadded to `shape`. float32."""
    values = jnp.asarray(code.values)[q.codes.astype(jnp.int32)] * q.absmax[:, None]  # [NB, B]
    size = int(np.prod(shape, dtype=np.int64))
    return values.reshape(-1)[:size].reshape(shape)


def zeros_quantized(shape: tuple[int, ...], code: CodeMap, block_size: int = 256) -> Quantized:
    """The quantised all-zero tensor of `shape` (codes point at the map's 0.0, absmax 0)."""
    size = int(np.prod(shape, dtype=np.int64))
    num_blocks = -(-size // block_size)
    zero_index = int(np.flatnonzero(code.values == 0.0)[0])
    return Quantized(
        codes=jnp.full((num_blocks, block_size), zero_index, jnp.uint8),
        absmax=jnp.zeros((num_blocks,), jnp.float32),
    )
