"""RT-1 ablations that change the action representation (paper App. D.4), as subclasses of
``TransformerNetwork`` (same token layout, image tokenizer and transformer):

* ``AutoregressiveTransformerNetwork`` ("RT-1 w/ auto-regressive actions"): the action tokens
  of the window are embedded and fed back (RT-1 zeroes them) and the attention mask is plainly
  causal, so action token k of step t sees the tokens before it: this step's tokens 0..k-1
  (teacher-forced labels in training) and every earlier step's. Inference decodes the A tokens
  of a step one transformer pass at a time, feeding each back (A passes per step, RT-1 one).
* ``ContinuousTransformerNetwork`` ("RT-1 w/ continuous actions"): the transformer's outputs at
  the A action positions (width ``vocab_size``, no longer read as logits) are concatenated
  and mapped by a ``ContinuousActionHead`` to the normalised float actions (MSE or Gaussian
  loss) and the ``terminate_episode`` logits.

Both keep ``initial_state``'s state layout (image-token cache, action tokens, ``seq_idx``)
and step it with ``TransformerNetwork.add_frame`` / ``transformer_network.next_state``; the
continuous model stores its tokenized predictions as the action tokens (RT-1 zeroes their
embeddings, so they never reach the transformer). The auto-regressive model is RT-1 with the
``autoregressive_actions`` field on.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp

from robotics_transformer.baselines import continuous_actions
from robotics_transformer.transformer_network import (NetworkState, TransformerNetwork,
                                                      action_logit_positions, next_state)


class AutoregressiveTransformerNetwork(TransformerNetwork):
  """RT-1 with auto-regressive action tokens (module docstring); same outputs as RT-1:
  ``TransformerNetwork`` with ``autoregressive_actions`` on by default."""

  autoregressive_actions: bool = True


class ContinuousTransformerNetwork(TransformerNetwork):
  """RT-1 with continuous actions (module docstring).

  Attributes (besides TransformerNetwork's):
    continuous_loss: "mse" or "gaussian" (``continuous_actions``).

  Outputs of the training call: ``action_loss`` [B, T] (the ``ContinuousActions`` per-frame
  loss), ``actions`` (the prediction at step T - 1), ``action_mean`` [B, T, float dims]
  (normalised), and for the token metrics ``action_labels`` (the targets' RT-1 tokens) and
  ``predicted_tokens`` (the predictions' tokens); no ``action_logits``.
  """

  continuous_loss: str = "mse"

  @property
  def codec(self) -> continuous_actions.ContinuousActions:
    tokenizer = self.action_tokenizer
    return continuous_actions.ContinuousActions(tokenizer.action_spec, tokenizer.action_order,
                                                self.continuous_loss)

  def setup(self):
    super().setup()
    self.action_head = continuous_actions.ContinuousActionHead.for_actions(
        self.codec, dtype=self.dtype)

  def _head(self, outputs: jax.Array, positions: jax.Array) -> dict[str, Any]:
    """Transformer outputs [B, L, V] at positions [B, ..., A] -> head outputs [B, ...]."""
    b = outputs.shape[0]
    flat = positions.reshape(b, -1)
    features = jnp.take_along_axis(outputs, flat[:, :, None], axis=1)
    features = features.reshape(positions.shape[:-1] + (-1,))
    return self.action_head(features)

  def __call__(self, observations: Mapping[str, jax.Array],
               actions: Mapping[str, jax.Array], train: bool = False) -> dict[str, Any]:
    outputs, _, labels = self.transformer_pass(observations, actions, train)
    b, t = labels.shape[:2]
    positions = action_logit_positions(t, self.tokens_per_image, self.tokens_per_action)
    head = self._head(outputs, jnp.broadcast_to(jnp.asarray(positions), (b,) + positions.shape))
    return self.codec.training_outputs(head, actions, labels, self.action_tokenizer)

  def infer_step(self, observation: Mapping[str, jax.Array], state: NetworkState
                 ) -> tuple[dict[str, jax.Array], NetworkState, dict[str, jax.Array]]:
    """One control step: (actions, new state, {"action_mean", "action_tokens"})."""
    window = self.add_frame(observation, state)
    outputs = self.window_logits(window.image_tokens, window.action_tokens)
    head = self._head(outputs, self.step_positions(window.time_step))
    actions = self.codec.decode(head)
    tokens = self.action_tokenizer.tokenize(actions)
    return actions, next_state(window, tokens), {"action_mean": head["mean"],
                                                 "action_tokens": tokens}
