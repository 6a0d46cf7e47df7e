"""Decoder-only transformer of RT-1 (original: ``transformer.py``, ``Transformer`` and
``_TransformerLayer``).

The original block: LayerNorm(1e-6) -> multi-head attention (Keras ``MultiHeadAttention``,
attention dropout) -> residual add -> LayerNorm(1e-6) -> ONE Dense(feed_forward_size) with no
activation -> dropout -> residual add. No final LayerNorm. Inputs go through ``token_emb``
Dense(feed_forward_size) plus ``position_emb``, a Dense applied to the one-hot position index;
``output_tokens`` Dense(vocab_size) gives logits at every position.

``feed_forward_type="swiglu"`` replaces the single Dense by RT-1-X's SwiGLU feed-forward
(Open X-Embodiment JAX release, ``FFNOptions.SWIGLU``): ``ff_out(swish(ff_hidden(y)) *
ff_gate(y))``, three bias-free Dense layers of width ``feed_forward_size``.
"""

from __future__ import annotations

import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

# Keras' masked softmax adds this to masked logits in float32.
_MASK_ADDER = -1e9


class MultiHeadAttention(nn.Module):
  """Self-attention with Keras ``MultiHeadAttention``'s parameter layout.

  ``query``/``key``/``value`` kernels are (width, num_heads, key_dim) with (num_heads, key_dim)
  biases; ``out`` is (num_heads, key_dim, width). The query is scaled by 1/sqrt(key_dim).
  """

  num_heads: int
  key_dim: int
  dropout_rate: float = 0.0
  dtype: Any = None

  @nn.compact
  def __call__(self, x: jax.Array, mask: jax.Array, train: bool = False
               ) -> tuple[jax.Array, jax.Array]:
    """x [B, S, W], mask [S, S] or [B, 1, S, S] (1 = may attend) -> (out [B, S, W],
    attention probabilities [B, heads, S, S])."""
    width = x.shape[-1]
    proj = lambda name: nn.DenseGeneral((self.num_heads, self.key_dim), dtype=self.dtype,
                                        kernel_init=nn.initializers.glorot_uniform(), name=name)
    q = proj("query")(x) * jnp.asarray(1.0 / math.sqrt(self.key_dim), self.dtype or x.dtype)
    k = proj("key")(x)
    v = proj("value")(x)
    logits = jnp.einsum("bqhd,bkhd->bhqk", q, k).astype(jnp.float32)
    logits = jnp.where(mask.astype(bool), logits, logits + _MASK_ADDER)
    probs = jax.nn.softmax(logits, axis=-1)
    dropped = nn.Dropout(self.dropout_rate)(probs, deterministic=not train)
    out = jnp.einsum("bhqk,bkhd->bqhd", dropped.astype(v.dtype), v)
    out = nn.DenseGeneral(width, axis=(-2, -1), dtype=self.dtype,
                          kernel_init=nn.initializers.glorot_uniform(), name="out")(out)
    return out, probs


class TransformerLayer(nn.Module):
  """One block of the original (``_TransformerLayer``)."""

  layer_size: int
  num_heads: int
  feed_forward_size: int
  dropout_rate: float = 0.1
  feed_forward_type: str = "dense"
  dtype: Any = None

  @nn.compact
  def __call__(self, x: jax.Array, mask: jax.Array, train: bool = False
               ) -> tuple[jax.Array, jax.Array]:
    y = nn.LayerNorm(epsilon=1e-6, dtype=self.dtype, name="layernorm1")(x)
    y, scores = MultiHeadAttention(self.num_heads, self.layer_size, self.dropout_rate,
                                   dtype=self.dtype, name="mha1")(y, mask, train=train)
    x = x + y
    y = nn.LayerNorm(epsilon=1e-6, dtype=self.dtype, name="layernorm2")(x)
    if self.feed_forward_type == "dense":
      y = nn.Dense(self.feed_forward_size, dtype=self.dtype,
                   kernel_init=nn.initializers.glorot_uniform(), name="ff")(y)
    elif self.feed_forward_type == "swiglu":
      dense = lambda name: nn.Dense(self.feed_forward_size, use_bias=False, dtype=self.dtype,
                                    kernel_init=nn.initializers.glorot_uniform(), name=name)
      y = dense("ff_out")(nn.swish(dense("ff_hidden")(y)) * dense("ff_gate")(y))
    else:
      raise ValueError(f"feed_forward_type must be 'dense' or 'swiglu', got "
                       f"{self.feed_forward_type!r}")
    y = nn.Dropout(self.dropout_rate)(y, deterministic=not train)
    return x + y, scores


class Transformer(nn.Module):
  """Decoder-only transformer: tokens [B, S, D] -> logits [B, S, vocab_size].

  Attributes:
    num_layers: number of blocks.
    layer_size: attention key/query/value size per head (Keras ``key_dim``).
    num_heads: attention heads.
    feed_forward_size: model width (``token_emb`` output and the per-block Dense).
    dropout_rate: attention and feed-forward dropout.
    vocab_size: output logits per position.
    return_attention_scores: also return each layer's attention probabilities.
    feed_forward_type: "dense" (the original's single Dense) or "swiglu" (RT-1-X).
    remat_layers: recompute each block in the backward pass (``nn.remat``) instead of keeping
      its activations: the [B, heads, S, S] attention tensors of all blocks are never live at
      once (a 12-layer, 2,016-token Gato-like step at batch 32 needs ~134 GiB without it).
      Same parameters and values; ~25-30% more training FLOPs (lowered counts, tiny and
      rt1-scale Gato-like).
  """

  num_layers: int = 1
  layer_size: int = 4096
  num_heads: int = 8
  feed_forward_size: int = 512
  dropout_rate: float = 0.1
  vocab_size: int = 256
  return_attention_scores: bool = False
  feed_forward_type: str = "dense"
  remat_layers: bool = False
  dtype: Any = None

  @nn.compact
  def __call__(self, x: jax.Array, attention_mask: jax.Array, train: bool = False):
    """Returns logits [B, S, vocab] (float32), plus the list of attention probabilities when
    ``return_attention_scores``."""
    seq_len = x.shape[1]
    dense = lambda n, name: nn.Dense(n, dtype=self.dtype,
                                     kernel_init=nn.initializers.glorot_uniform(), name=name)
    x = dense(self.feed_forward_size, "token_emb")(x)
    positions = jax.nn.one_hot(jnp.arange(seq_len), seq_len, dtype=x.dtype)
    x = x + dense(self.feed_forward_size, "position_emb")(positions)[None]
    # argnum 3 is ``train`` (0 is the module): a Python bool, static under remat.
    layer_class = (nn.remat(TransformerLayer, static_argnums=(3,)) if self.remat_layers
                   else TransformerLayer)
    scores = []
    for i in range(self.num_layers):
      x, s = layer_class(self.layer_size, self.num_heads, self.feed_forward_size,
                         self.dropout_rate, self.feed_forward_type, dtype=self.dtype,
                         name=f"layer_{i}")(x, attention_mask, train)
      scores.append(s)
    logits = dense(self.vocab_size, "output_tokens")(x).astype(jnp.float32)
    if self.return_attention_scores:
      return logits, scores
    return logits
