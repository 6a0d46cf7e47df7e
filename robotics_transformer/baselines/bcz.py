"""A BC-Z-like policy (Jang et al. 2022, as the RT-1 paper compares it): a ResNet-18 FiLM'd by
the instruction embedding, feed-forward (each frame on its own, no history), continuous actions.

Per frame: pad-then-crop augmentation in training (RT-1's, ``preprocessors``), optional resize
to ``image_resolution`` squared, ``FilmResNet``, global average pooling, an MLP (ReLU) and a
``ContinuousActionHead``. BC-Z predicts a chunk of future actions with a Huber loss; here the
head predicts the current action with the same losses as RT-1's continuous ablation, so the
comparison isolates the architecture. Windows of any length T are accepted and every frame is
supervised (the same windows and loss weights as RT-1); the prediction for frame t depends on
frame t only.

Contract (``TransformerNetwork``'s): ``__call__(observations, actions, train)`` ->
``action_loss`` [B, T], ``actions`` (step T - 1), ``action_mean``, ``action_labels`` and
``predicted_tokens`` (RT-1 tokens, for the accuracy metrics); ``initial_state(batch_size)``
(only ``seq_idx``: nothing is cached) and ``infer_step(observation, state)``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from robotics_transformer import specs as specs_lib
from robotics_transformer.baselines import continuous_actions
from robotics_transformer.baselines.resnet import RESNET18_BLOCKS, RESNET18_WIDTHS, FilmResNet
from robotics_transformer.film_efficientnet import preprocessors
from robotics_transformer.film_efficientnet.pretrained_efficientnet_encoder import resize_bilinear
from robotics_transformer.tokenizers.action_tokenizer import RT1ActionTokenizer


class BCZNetwork(nn.Module):
  """BC-Z-like network (module docstring).

  Attributes:
    action_spec, action_order: as ``TransformerNetwork`` (None: the released ones).
    vocab_size: bins of the RT-1 tokenizer used for the token accuracy metrics.
    time_sequence_length: frames per training window (each processed independently).
    resnet_widths, resnet_blocks: the ResNet (ResNet-18 by default).
    head_hidden_sizes: widths of the MLP between the pooled features and the head.
    continuous_loss: "mse" or "gaussian".
    image_resolution: resize frames to this square size first (None: keep the input size).
    crop_images: RT-1's pad-then-crop augmentation in training (needs the ``crop`` rng).
    dtype: computation dtype (None: float32).
  """

  action_spec: Mapping[str, specs_lib.BoundedArraySpec] | None = None
  action_order: Sequence[str] | None = None
  vocab_size: int = 256
  time_sequence_length: int = 1
  resnet_widths: Sequence[int] = RESNET18_WIDTHS
  resnet_blocks: Sequence[int] = RESNET18_BLOCKS
  head_hidden_sizes: Sequence[int] = (256, 256)
  continuous_loss: str = "mse"
  image_resolution: int | None = None
  crop_images: bool = True
  dtype: Any = None

  @property
  def action_tokenizer(self) -> RT1ActionTokenizer:
    return continuous_actions.action_tokenizer(self.action_spec, self.action_order,
                                               self.vocab_size)

  @property
  def codec(self) -> continuous_actions.ContinuousActions:
    tokenizer = self.action_tokenizer
    return continuous_actions.ContinuousActions(tokenizer.action_spec, tokenizer.action_order,
                                                self.continuous_loss)

  def initial_state(self, batch_size: int) -> dict[str, jax.Array]:
    return {"seq_idx": jnp.zeros((batch_size,), jnp.int32)}

  def setup(self):
    self.resnet = FilmResNet(self.resnet_widths, self.resnet_blocks, dtype=self.dtype)
    self.hidden = [nn.Dense(n, dtype=self.dtype, name=f"hidden_{i}")
                   for i, n in enumerate(self.head_hidden_sizes)]
    self.action_head = continuous_actions.ContinuousActionHead.for_actions(
        self.codec, dtype=self.dtype)

  def _head(self, images: jax.Array, context: jax.Array, train: bool) -> dict[str, Any]:
    """uint8 frames [B, T, H, W, 3] + context [B, T, D] -> head outputs [B, T, ...]."""
    if images.ndim != 5 or images.shape[-1] != 3:
      raise ValueError(f"observations['image']: expected [B, T, H, W, 3], got {images.shape}")
    if context.shape[:2] != images.shape[:2] or context.ndim != 3:
      raise ValueError(f"observations['natural_language_embedding']: expected "
                       f"{images.shape[:2]} + [D], got {context.shape}")
    crop = train and self.crop_images
    images = preprocessors.convert_dtype_and_crop_images(
        images, training=crop, rng=self.make_rng("crop") if crop else None)
    if self.image_resolution is not None:
      images = resize_bilinear(images, self.image_resolution, self.image_resolution)
    b, t = images.shape[:2]
    features = self.resnet(images.reshape((b * t,) + images.shape[2:]),
                           context.reshape(b * t, -1).astype(jnp.float32), train=train)
    x = jnp.mean(features, axis=(1, 2))
    for layer in self.hidden:
      x = nn.relu(layer(x))
    head = self.action_head(x)
    return jax.tree_util.tree_map(lambda y: y.reshape((b, t) + y.shape[1:]), head)

  def __call__(self, observations: Mapping[str, jax.Array],
               actions: Mapping[str, jax.Array], train: bool = False) -> dict[str, Any]:
    """Training call over windows [B, T, ...] (module docstring)."""
    images = observations["image"]
    if images.shape[1] != self.time_sequence_length:
      raise ValueError(f"observations['image'] has {images.shape[1]} frames, the network's "
                       f"time_sequence_length is {self.time_sequence_length}")
    tokenizer, codec = self.action_tokenizer, self.codec
    labels = tokenizer.tokenize(actions)
    if labels.shape[:2] != images.shape[:2]:
      raise ValueError(f"actions have leading shape {labels.shape[:2]}, observations "
                       f"{images.shape[:2]}")
    head = self._head(images, observations["natural_language_embedding"], train)
    return codec.training_outputs(head, actions, labels, tokenizer)

  def infer_step(self, observation: Mapping[str, jax.Array], state: dict[str, jax.Array]
                 ) -> tuple[dict[str, jax.Array], dict[str, jax.Array], dict[str, jax.Array]]:
    """One control step (the state only counts frames): (actions, state, aux)."""
    head = self._head(observation["image"][:, None],
                      observation["natural_language_embedding"][:, None], train=False)
    head = jax.tree_util.tree_map(lambda y: y[:, 0], head)
    actions = self.codec.decode(head)
    new_state = {"seq_idx": jnp.minimum(state["seq_idx"] + 1, self.time_sequence_length)}
    return actions, new_state, {"action_mean": head["mean"],
                                "action_tokens": self.action_tokenizer.tokenize(actions)}
