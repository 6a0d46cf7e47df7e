"""A Gato-like policy (Reed et al. 2022, as the RT-1 paper describes its baseline): image
patch tokens computed without the instruction, instruction tokens beside them (late fusion),
and auto-regressive action tokens, in RT-1's decoder-only transformer.

Per frame (``GatoImageTokenizer``): the image is resized to ``image_resolution`` squared,
scaled to [-1, 1] and divided by sqrt(patch_size) (Gato's normalisation), cut into
``patch_size`` squared patches; each patch goes through a conv and one pre-activation residual
block (GroupNorm, GELU, 3x3 conv, twice) as Gato's per-patch ResNet block, is flattened and
projected to the token width, plus a learned position embedding per patch. The instruction
embedding (the batch's 512-d sentence embedding: the data carries no raw text to tokenize, so
this stays a pre-trained embedding, unlike Gato's SentencePiece tokens) becomes
``num_instruction_tokens`` tokens through a Dense layer and is placed before the patches. Nothing
conditions the image tokens on the instruction; they meet only in attention.

``GatoNetwork`` is ``AutoregressiveTransformerNetwork`` with this tokenizer in place of the
FiLM-EfficientNet (+ TokenLearner): per step ``num_instruction_tokens + P`` observation tokens
then the 11 action tokens, a causal mask, action tokens fed back (teacher-forced in training,
decoded one pass per token at inference). The EfficientNet/TokenLearner attributes it inherits
are unused.
"""

from __future__ import annotations

import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from robotics_transformer.baselines.rt1_variants import AutoregressiveTransformerNetwork
from robotics_transformer.film_efficientnet.pretrained_efficientnet_encoder import resize_bilinear
from robotics_transformer.transformer import Transformer


def patch_grid_size(resolution: int, patch_size: int) -> int:
  """Patches per side of a ``resolution`` squared image."""
  if resolution % patch_size:
    raise ValueError(f"Gato: image_resolution {resolution} is not a multiple of patch_size "
                     f"{patch_size}")
  return resolution // patch_size


class GatoImageTokenizer(nn.Module):
  """Float images [B, T, H, W, 3] in [0, 1] + context [B, T, D] -> tokens [B, T, K + P, C]
  (K instruction tokens, then the P = (resolution / patch_size)^2 patch tokens).

  Attributes:
    embedding_output_dim: C, the token width.
    resolution: square size the images are resized to (a multiple of ``patch_size``).
    patch_size: patch side in pixels.
    patch_channels: width of the per-patch residual block.
    num_instruction_tokens: K.
    dtype: computation dtype.
  """

  embedding_output_dim: int
  resolution: int
  patch_size: int = 16
  patch_channels: int = 32
  num_instruction_tokens: int = 1
  dtype: Any = None

  @nn.compact
  def __call__(self, images: jax.Array, context: jax.Array, train: bool = False) -> jax.Array:
    del train  # No dropout or batch statistics.
    if images.ndim != 5 or context.ndim != 3 or context.shape[:2] != images.shape[:2]:
      raise ValueError(f"GatoImageTokenizer: expected images [B, T, H, W, 3] and context "
                       f"[B, T, D], got {images.shape} and {context.shape}")
    b, t = images.shape[:2]
    n = patch_grid_size(self.resolution, self.patch_size)
    p, c = self.patch_size, self.patch_channels
    x = resize_bilinear(images.astype(jnp.float32), self.resolution, self.resolution)
    x = ((2.0 * x - 1.0) / math.sqrt(p)).astype(self.dtype or jnp.float32)
    x = x.reshape(b * t, n, p, n, p, 3).transpose(0, 1, 3, 2, 4, 5).reshape(-1, p, p, 3)
    conv = lambda name: nn.Conv(c, (3, 3), padding="SAME", dtype=self.dtype, name=name)
    norm = lambda name: nn.GroupNorm(math.gcd(32, c), dtype=self.dtype, name=name)
    x = conv("patch_conv")(x)
    y = conv("block_conv1")(nn.gelu(norm("block_norm1")(x)))
    x = x + conv("block_conv2")(nn.gelu(norm("block_norm2")(y)))
    tokens = nn.Dense(self.embedding_output_dim, dtype=self.dtype, name="patch_embedding")(
        x.reshape(b * t, n * n, p * p * c))
    position = self.param("patch_position_embedding", nn.initializers.normal(0.02),
                          (n * n, self.embedding_output_dim))
    tokens = (tokens + position.astype(tokens.dtype)).reshape(b, t, n * n, -1)
    instruction = nn.Dense(self.num_instruction_tokens * self.embedding_output_dim,
                           dtype=self.dtype, name="instruction_embedding")(context)
    instruction = instruction.reshape(b, t, self.num_instruction_tokens, -1)
    return jnp.concatenate([instruction.astype(tokens.dtype), tokens], axis=2)


class GatoNetwork(AutoregressiveTransformerNetwork):
  """Gato-like network (module docstring). ``image_resolution`` is required.

  Attributes (besides the transformer, action and window attributes of TransformerNetwork):
    patch_size, patch_channels, num_instruction_tokens: of ``GatoImageTokenizer``.
  """

  patch_size: int = 16
  patch_channels: int = 32
  num_instruction_tokens: int = 1

  @property
  def tokens_per_image(self) -> int:
    if self.image_resolution is None:
      raise ValueError("GatoNetwork needs image_resolution (the patch grid's image size)")
    return (self.num_instruction_tokens
            + patch_grid_size(self.image_resolution, self.patch_size) ** 2)

  def setup(self):
    self.image_tokenizer = GatoImageTokenizer(
        self.token_embedding_size, self.image_resolution, self.patch_size, self.patch_channels,
        self.num_instruction_tokens, dtype=self.dtype)
    self.action_token_emb = nn.Dense(self.token_embedding_size, dtype=self.dtype)
    self.transformer = Transformer(
        num_layers=self.num_layers, layer_size=self.layer_size, num_heads=self.num_heads,
        feed_forward_size=self.feed_forward_size, dropout_rate=self.dropout_rate,
        vocab_size=self.vocab_size, return_attention_scores=self.return_attention_scores,
        remat_layers=self.remat_layers, dtype=self.dtype)
