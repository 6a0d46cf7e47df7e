"""The RT-1 agent: loss over a batch of windows, the gradient step and the eval step (the
original's ``SequenceAgent`` in ``sequence_agent.py``, a TF-Agents ``TFAgent``).

Loss. The network's training call returns ``action_loss`` [B, T]: the per-target
cross-entropy divided by ``B * T * tokens_per_step`` and averaged over the action tokens (the
original normalisation). The original agent multiplies it by a validity mask and takes
``reduce_mean`` over [B, T]; here the mask is ``pad_mask[b, t] * loss_mask[b]`` (padded
frames before the episode start and windows ending on the episode's final step contribute 0)::

    loss = mean_{b, t}(action_loss[b, t] * pad_mask[b, t] * loss_mask[b])

(the mean divides by B * T, masked entries included, as the original's ``reduce_mean``).
That is ``loss_normalization="original"``. Its scale, CE / (B * T * tokens_per_step), shrinks
with the batch: at B = 32, T = 6 over a quarter of the gradient entries fall below Adam's
epsilon and large batches train slower. ``"per_target"`` (this project's default) optimises
the mean over the weighted targets instead, independent of B and T: for token models (outputs
with ``action_logits``) the cross-entropy per (b, t, token) target,
``sum(ce * w) / sum(w)``; for continuous heads the per-frame loss, ``sum(action_loss * w) /
sum(w)`` (``w`` the weights above; a batch whose weights are all 0 has loss 0).

Gradient step. Gradient entries that are NaN or Inf are replaced by 0 before the optimiser
(the original's ``_apply_gradients``); their number is the ``nonfinite_grads`` metric. A step
whose batch holds a NaN or Inf float (observation or action), whose loss is not finite or whose
new BatchNorm statistics are not finite is *skipped*: params, optimiser state and statistics
stay as they were (only ``step`` advances, so the data order and rng stream are unchanged), its
token metrics and loss are left out (count 0), and it counts 1 in ``nonfinite_steps`` (the
original zeroed the gradients only: one NaN input made every BatchNorm statistic NaN, which
training-mode losses do not show but inference does). With
``accumulation_steps = k > 1`` the batch is split into k micro-batches (window ``j`` goes to
micro-batch ``j % k``, so each device contributes equally to each), each micro-batch's loss is
the formula above on that micro-batch, and the step applies the mean of their gradients;
BatchNorm statistics are threaded through the micro-batches in order.

Metrics are ``{name: float32[2] = (total, count)}`` so they add up exactly over steps and
eval batches; :func:`summarize` divides. Token metrics count the (b, t, token) targets with
non-zero weight: ``cross_entropy`` (nats per token; token models only), ``accuracy`` (argmax == label), per time
step ``accuracy/step_<t>``, per action key ``accuracy/<key>`` and ``bin_error/<key>`` (mean
``|predicted token - label|`` in bins: exact-bin accuracy counts a one-bin miss as a miss; for
``terminate_episode`` the distance between category indices); plus ``loss`` (the optimised
loss), ``grad_norm`` (after zeroing), ``nonfinite_grads``, ``nonfinite_steps`` (summarised: the
fraction of steps skipped) and ``learning_rate``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from robotics_transformer.sequence_agent import train_state as train_state_lib
from robotics_transformer.sequence_agent.train_state import Schedule, TrainState
from robotics_transformer.specs import Batch

Metrics = dict[str, jax.Array]


def loss_weights(pad_mask: jax.Array, loss_mask: jax.Array) -> jax.Array:
  """float32 [B, T]: ``pad_mask[b, t] * loss_mask[b]``."""
  return pad_mask.astype(jnp.float32) * loss_mask.astype(jnp.float32)[:, None]


LOSS_NORMALIZATIONS = ("original", "per_target")


def agent_loss(action_loss: jax.Array, pad_mask: jax.Array, loss_mask: jax.Array) -> jax.Array:
  """The original's scalar: ``mean(action_loss * weights)`` over [B, T] (module docstring)."""
  return jnp.mean(action_loss.astype(jnp.float32) * loss_weights(pad_mask, loss_mask))


def per_target_loss(outputs: Mapping[str, jax.Array], weights: jax.Array) -> jax.Array:
  """Mean loss over the weighted targets (module docstring, ``"per_target"``).

  Args:
    outputs: the network's training outputs; ``action_logits`` [B, T, A, V] with
      ``action_labels`` [B, T, A] (token models), else ``action_loss`` [B, T].
    weights: float32 [B, T] (:func:`loss_weights`).
  """
  if "action_logits" in outputs:
    ce = optax.softmax_cross_entropy_with_integer_labels(
        outputs["action_logits"].astype(jnp.float32), outputs["action_labels"])
    w = jnp.broadcast_to(weights[:, :, None], ce.shape)
    return jnp.sum(ce * w) / jnp.maximum(jnp.sum(w), 1.0)
  loss = outputs["action_loss"].astype(jnp.float32)
  return jnp.sum(loss * weights) / jnp.maximum(jnp.sum(weights), 1.0)


def optimised_loss(outputs: Mapping[str, jax.Array], pad_mask: jax.Array,
                   loss_mask: jax.Array, normalization: str) -> jax.Array:
  """The scalar the agent minimises under ``normalization`` (``LOSS_NORMALIZATIONS``)."""
  if normalization == "original":
    return agent_loss(outputs["action_loss"], pad_mask, loss_mask)
  return per_target_loss(outputs, loss_weights(pad_mask, loss_mask))


def zero_nonfinite(grads: Any) -> tuple[Any, jax.Array]:
  """(grads with NaN/Inf entries replaced by 0, int32 number of replaced entries)."""
  finite = jax.tree_util.tree_map(jnp.isfinite, grads)
  clean = jax.tree_util.tree_map(lambda g, ok: jnp.where(ok, g, jnp.zeros_like(g)), grads,
                                 finite)
  count = sum((jnp.size(ok) - jnp.sum(ok)).astype(jnp.int32)
              for ok in jax.tree_util.tree_leaves(finite))
  return clean, jnp.asarray(count, jnp.int32)


def all_finite(tree: Any) -> jax.Array:
  """bool scalar: every floating-point entry of ``tree`` is finite (other dtypes count as finite)."""
  checks = [jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(tree)
            if jnp.issubdtype(jnp.asarray(x).dtype, jnp.inexact)]
  return jnp.all(jnp.stack(checks)) if checks else jnp.asarray(True)


def keep_if(ok: jax.Array, new: Any, old: Any) -> Any:
  """``new`` where the bool scalar ``ok`` holds, else ``old`` (leaf by leaf, same structure)."""
  return jax.tree_util.tree_map(lambda n, o: jnp.where(ok, n, o), new, old)


def _pair(total: jax.Array, count: jax.Array | float = 1.0) -> jax.Array:
  return jnp.stack([jnp.asarray(total, jnp.float32), jnp.asarray(count, jnp.float32)])


def token_metrics(outputs: Mapping[str, jax.Array], weights: jax.Array,
                  token_slices: Mapping[str, slice]) -> Metrics:
  """Cross-entropy and accuracies over the weighted targets (module docstring)."""
  labels = outputs["action_labels"]  # [B, T, A]
  num_tokens = labels.shape[-1]
  w = jnp.broadcast_to(weights[:, :, None], labels.shape)
  correct = (outputs["predicted_tokens"] == labels).astype(jnp.float32) * w
  distance = jnp.abs(outputs["predicted_tokens"].astype(jnp.float32)
                     - labels.astype(jnp.float32)) * w
  metrics = {"accuracy": _pair(jnp.sum(correct), jnp.sum(w))}
  if "action_logits" in outputs:  # Token models; continuous-action heads have no logits.
    logits = outputs["action_logits"].astype(jnp.float32)  # [B, T, A, V]
    ce = optax.softmax_cross_entropy_with_integer_labels(logits, labels) * w
    metrics["cross_entropy"] = _pair(jnp.sum(ce), jnp.sum(w))
  for t in range(labels.shape[1]):
    metrics[f"accuracy/step_{t}"] = _pair(jnp.sum(correct[:, t]), jnp.sum(w[:, t]))
  for key, sl in token_slices.items():
    if sl.stop > num_tokens:
      raise ValueError(f"token slice of {key!r} ({sl}) exceeds the {num_tokens} action tokens")
    metrics[f"accuracy/{key}"] = _pair(jnp.sum(correct[..., sl]), jnp.sum(w[..., sl]))
    metrics[f"bin_error/{key}"] = _pair(jnp.sum(distance[..., sl]), jnp.sum(w[..., sl]))
  return metrics


def summarize(metrics: Mapping[str, Any]) -> dict[str, float]:
  """``{name: total / count}`` as Python floats (NaN where count is 0)."""
  out = {}
  for name, value in metrics.items():
    total, count = np.asarray(jax.device_get(value), np.float64)
    out[name] = float(total / count) if count else float("nan")
  return out


def add_metrics(a: Metrics | None, b: Metrics) -> Metrics:
  """Element-wise sum of two metric dicts (``a`` None: ``b``)."""
  if a is None:
    return dict(b)
  if set(a) != set(b):
    raise ValueError(f"metric names differ: {sorted(set(a) ^ set(b))}")
  return {k: a[k] + b[k] for k in a}


def eval_step(network: nn.Module, variables: Mapping[str, Any], batch: Batch,
              loss_normalization: str = "original") -> Metrics:
  """Metrics of ``network`` in inference mode on a batch; needs no optimiser (pure; jit it
  with ``network`` and ``loss_normalization`` bound, e.g. by ``functools.partial``).

  Args:
    network: a module with ``SequenceAgent``'s training-call contract.
    variables: ``{"params": ..., "batch_stats": ...}`` (no ``batch_stats``: none).
    batch: the training-batch structure: ``observation`` and ``action`` [B, T, ...],
      ``pad_mask`` [B, T], ``loss_mask`` [B].
    loss_normalization: of the ``loss`` metric, "original" or "per_target" (module docstring).

  Returns:
    The token metrics (``token_metrics``, weights ``pad_mask * loss_mask``) and ``loss``, each
    a (total, count) pair.
  """
  if loss_normalization not in LOSS_NORMALIZATIONS:
    raise ValueError(f"loss_normalization: expected one of {LOSS_NORMALIZATIONS}, got "
                     f"{loss_normalization!r}")
  variables = {"params": variables["params"], "batch_stats": variables.get("batch_stats", {})}
  outputs = network.apply(variables, batch["observation"], batch["action"], train=False)
  weights = loss_weights(batch["pad_mask"], batch["loss_mask"])
  metrics = token_metrics(outputs, weights, network.action_tokenizer.token_slices())
  metrics["loss"] = _pair(optimised_loss(outputs, batch["pad_mask"], batch["loss_mask"],
                                         loss_normalization))
  return metrics


def fed_back_metrics(network: nn.Module, variables: Mapping[str, Any], batch: Batch) -> Metrics:
  """Action-token accuracy at each window's last frame with the network's own actions fed back.

  The network decodes the window frame by frame from an empty state through its inference
  path (``initial_state``, then ``infer_step`` per frame, as ``SequencePolicy`` steps it in
  closed loop). The frames are the demo's, but the action tokens it conditions on are its
  own predictions. ``eval_step``'s ``accuracy/step_{T-1}`` scores the same frames and targets
  with the demo's actions fed instead (teacher forcing). The gap between the two is what
  feeding back its own actions costs. A network that never sees its action tokens (RT-1 zeroes
  their embeddings) scores the same on both, up to float rounding.

  Args:
    network: a module with ``initial_state(B)``, ``infer_step`` (aux ``action_tokens`` [B, A])
      and ``action_tokenizer``.
    variables: ``{"params": ..., "batch_stats": ...}``.
    batch: the training-batch structure (``observation`` ``image`` uint8 [B, T, H, W, 3] and
      ``natural_language_embedding`` [B, T, D], ``action`` [B, T, ...], ``pad_mask`` [B, T],
      ``loss_mask`` [B]).

  Returns:
    ``{"fed_back/accuracy": (correct tokens, tokens)}`` over the last frames with weight
    ``pad_mask[:, -1] * loss_mask``.
  """
  variables = {"params": variables["params"], "batch_stats": variables.get("batch_stats", {})}
  observation = batch["observation"]
  frames = {key: jnp.moveaxis(observation[key], 1, 0)
            for key in ("image", "natural_language_embedding")}  # [T, B, ...]

  def step(state, frame):
    _, state, aux = network.apply(variables, frame, state, method="infer_step")
    return state, aux["action_tokens"]

  _, tokens = jax.lax.scan(step, network.initial_state(batch["pad_mask"].shape[0]), frames)
  labels = network.action_tokenizer.tokenize(jax.tree.map(lambda x: x[:, -1], batch["action"]))
  weights = loss_weights(batch["pad_mask"], batch["loss_mask"])[:, -1]  # [B]
  correct = (tokens[-1] == labels).astype(jnp.float32) * weights[:, None]
  return {"fed_back/accuracy": _pair(jnp.sum(correct), jnp.sum(weights) * labels.shape[-1])}


def split_microbatches(batch: Batch, k: int) -> Batch:
  """Batch [B, ...] -> [k, B / k, ...]; micro-batch i holds windows j with j % k == i."""
  def split(x):
    b = x.shape[0]
    if b % k:
      raise ValueError(f"batch size {b} is not divisible by accumulation_steps {k}")
    return jnp.swapaxes(x.reshape((b // k, k) + x.shape[1:]), 0, 1)
  return jax.tree_util.tree_map(split, batch)


class SequenceAgent:
  """Loss, gradient step and eval step of RT-1 (the original ``SequenceAgent``).

  Args:
    network: a ``TransformerNetwork`` (or any module with its training call contract:
      ``apply(variables, observations, actions, train, rngs=...)`` returning
      ``action_logits``, ``action_labels``, ``action_loss``, ``predicted_tokens``).
    tx: the optimiser, e.g. from ``train_state.make_optimizer``.
    learning_rate: the schedule (logged as ``learning_rate``).
    accumulation_steps: micro-batches per step (module docstring).
    freeze_efficientnet: keep the EfficientNet's BatchNorm statistics fixed too (its weights
      are frozen by ``tx``).
    loss_normalization: "original" or "per_target" (module docstring).
  """

  def __init__(self, network: nn.Module, tx: optax.GradientTransformation,
               learning_rate: Schedule, *, accumulation_steps: int = 1,
               freeze_efficientnet: bool = False, loss_normalization: str = "original"):
    if accumulation_steps < 1:
      raise ValueError(f"accumulation_steps must be >= 1, got {accumulation_steps}")
    if loss_normalization not in LOSS_NORMALIZATIONS:
      raise ValueError(f"loss_normalization: expected one of {LOSS_NORMALIZATIONS}, got "
                       f"{loss_normalization!r}")
    self.loss_normalization = loss_normalization
    self.network = network
    self.tx = tx
    self.learning_rate = learning_rate
    self.accumulation_steps = accumulation_steps
    self.freeze_efficientnet = freeze_efficientnet
    self._token_slices = network.action_tokenizer.token_slices()

  def init_state(self, variables: Mapping[str, Any], rng: jax.Array) -> TrainState:
    return train_state_lib.create_train_state(variables, self.tx, rng)

  def _forward(self, params, batch_stats, batch: Batch, rng: jax.Array):
    """The training call: (outputs, updated batch_stats)."""
    variables = {"params": params, "batch_stats": batch_stats}
    dropout_rng, crop_rng = jax.random.split(rng)
    outputs, updates = self.network.apply(
        variables, batch["observation"], batch["action"], train=True,
        rngs={"dropout": dropout_rng, "crop": crop_rng}, mutable=["batch_stats"])
    return outputs, updates.get("batch_stats", batch_stats)

  def _grads(self, params, batch_stats, batch: Batch, rng: jax.Array):
    """(loss, token metrics, new batch_stats, grads) on one (micro-)batch."""
    def loss_fn(p):
      outputs, new_stats = self._forward(p, batch_stats, batch, rng)
      loss = optimised_loss(outputs, batch["pad_mask"], batch["loss_mask"],
                            self.loss_normalization)
      return loss, (outputs, new_stats)

    (loss, (outputs, new_stats)), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
    weights = loss_weights(batch["pad_mask"], batch["loss_mask"])
    return loss, token_metrics(outputs, weights, self._token_slices), new_stats, grads

  def train_step(self, state: TrainState, batch: Batch) -> tuple[TrainState, Metrics]:
    """One optimiser step on a batch (pure; jit it). Returns (new state, metrics)."""
    step_rng = jax.random.fold_in(state.rng, state.step)
    k = self.accumulation_steps
    if k == 1:
      loss, metrics, batch_stats, grads = self._grads(state.params, state.batch_stats, batch,
                                                      step_rng)
    else:
      def body(carry, xs):
        stats, grad_sum, metric_sum, loss_sum = carry
        micro, i = xs
        loss, metrics, stats, grads = self._grads(state.params, stats, micro,
                                                  jax.random.fold_in(step_rng, i))
        grad_sum = jax.tree_util.tree_map(jnp.add, grad_sum, grads)
        metric_sum = jax.tree_util.tree_map(jnp.add, metric_sum, metrics)
        return (stats, grad_sum, metric_sum, loss_sum + loss), None

      micro = split_microbatches(batch, k)
      first = jax.tree_util.tree_map(lambda x: x[0], micro)
      metric_shapes = jax.eval_shape(
          lambda: self._grads(state.params, state.batch_stats, first, step_rng)[1])
      init = (state.batch_stats, jax.tree_util.tree_map(jnp.zeros_like, state.params),
              jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), metric_shapes),
              jnp.zeros((), jnp.float32))
      (batch_stats, grads, metrics, loss), _ = jax.lax.scan(body, init, (micro, jnp.arange(k)))
      grads = jax.tree_util.tree_map(lambda g: g / k, grads)
      loss = loss / k
    grads, nonfinite = zero_nonfinite(grads)
    updates, opt_state = self.tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    if self.freeze_efficientnet:
      batch_stats = train_state_lib.keep_frozen_statistics(state.batch_stats, batch_stats)
    ok = (all_finite((batch["observation"], batch["action"])) & jnp.isfinite(loss)
          & all_finite(batch_stats))
    metrics = {k: jnp.where(ok, v, jnp.zeros_like(v)) for k, v in metrics.items()}
    metrics.update({
        "loss": jnp.where(ok, _pair(loss), jnp.zeros(2, jnp.float32)),
        "grad_norm": _pair(optax.global_norm(grads)),
        "nonfinite_grads": _pair(nonfinite),
        "nonfinite_steps": _pair(1.0 - ok.astype(jnp.float32)),
        "learning_rate": _pair(self.learning_rate(state.step)),
    })
    new_state = state.replace(step=state.step + 1,
                              params=keep_if(ok, params, state.params),
                              batch_stats=keep_if(ok, batch_stats, state.batch_stats),
                              opt_state=keep_if(ok, opt_state, state.opt_state))
    return new_state, metrics

  def eval_step(self, state: TrainState, batch: Batch) -> Metrics:
    """Metrics of the network in inference mode on a batch (pure; jit it): the free
    :func:`eval_step` on the state's params and BatchNorm statistics."""
    return eval_step(self.network, {"params": state.params, "batch_stats": state.batch_stats},
                     batch, self.loss_normalization)
