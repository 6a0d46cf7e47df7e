"""The inference policy of RT-1 (original: ``sequence_agent.SequencePolicy``, the TF-Agents
policy wrapping ``TransformerNetwork`` that the released SavedModels export).

:class:`SequencePolicy` holds a config and the network's variables and steps a batch of
episodes one control step at a time: ``initial_state(batch_size)``, then
``step(state, observation) -> (action_dict, state)`` (jitted). Each step encodes only the new
frame into the network's image-token cache of the last ``time_sequence_length`` frames
(rolled left once full, like the original's ``network_state``) and decodes all action tokens
in one transformer pass (``TransformerNetwork.infer_step``).

:func:`load_policy` builds one from a converted-policy directory
(:mod:`robotics_transformer.checkpoints.policy_format`) or a training workdir
(``robotics_transformer.sequence_agent.checkpointing``).

:meth:`SequencePolicy.policy_fn` adapts a policy to the simulator's interface
``policy_fn(policy_state, observation, rng) -> (action_dict, policy_state)``; it resizes
images when the simulator renders at a size other than the policy's.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from robotics_transformer import models, specs
from robotics_transformer.film_efficientnet import batch_norm_folding
from robotics_transformer.sequence_agent import parameter_casting
from robotics_transformer.specs import Actions, Observation, PolicyFn
from robotics_transformer.transformer_network import NetworkState, TransformerNetwork


def resize_images(images: jax.Array, height: int, width: int) -> jax.Array:
  """uint8 images [..., H, W, 3] -> uint8 [..., height, width, 3] (bilinear, antialiased when
  shrinking; a no-op when the size already matches)."""
  if images.shape[-3:-1] == (height, width):
    return images
  shape = images.shape[:-3] + (height, width, images.shape[-1])
  resized = jax.image.resize(images.astype(jnp.float32), shape, method="bilinear",
                             antialias=True)
  return jnp.clip(jnp.round(resized), 0, 255).astype(jnp.uint8)


class VariableMismatchError(ValueError):
  """Variables that are not those of the config's network."""


def clip_to_spec(actions: Actions, spec: Mapping[str, Any]) -> Actions:
  """``actions`` with every key of ``spec`` clipped to its bounds (other keys as they are)."""
  return {k: jnp.clip(v, spec[k].minimum, spec[k].maximum).astype(v.dtype) if k in spec else v
          for k, v in actions.items()}


def check_variables(network: TransformerNetwork, config: ml_collections.ConfigDict,
                    variables: Mapping[str, Any]) -> None:
  """Raises a ValueError listing missing / unexpected / mis-shaped variables when
  ``variables`` are not those of ``network`` (e.g. a checkpoint of another model)."""
  expected = jax.eval_shape(
      lambda: models.init_variables(network, config.model, jax.random.PRNGKey(0)))
  want = {jax.tree_util.keystr(k): v.shape
          for k, v in jax.tree_util.tree_leaves_with_path(dict(expected))}
  got = {jax.tree_util.keystr(k): tuple(v.shape)
         for k, v in jax.tree_util.tree_leaves_with_path(dict(variables))}
  missing, unexpected = sorted(set(want) - set(got)), sorted(set(got) - set(want))
  shapes = sorted(f"{k}: {got[k]} != {want[k]}" for k in set(want) & set(got)
                  if tuple(got[k]) != tuple(want[k]))
  if missing or unexpected or shapes:
    raise VariableMismatchError(
        f"variables do not match the {config.get('name', '?')!r} config's network: "
        f"{len(missing)} missing (e.g. {missing[:3]}), {len(unexpected)} unexpected "
        f"(e.g. {unexpected[:3]}), {len(shapes)} with other shapes (e.g. {shapes[:3]})")


def fold_network(network: TransformerNetwork, variables: Mapping[str, Any],
                 config: ml_collections.ConfigDict) -> tuple[TransformerNetwork, dict]:
  """(``network`` with ``fold_batch_norm=True``, its folded variables) from the unfolded pair.

  Raises a ValueError for a network without a FiLM-EfficientNet (nothing to fold).
  """
  architecture = config.model.get("architecture", "rt1")
  if getattr(network, "fold_batch_norm", None) is not False:
    raise ValueError(f"fold_batch_norm: the {architecture!r} network has no foldable "
                     "FiLM-EfficientNet BatchNorms")
  folded, count = batch_norm_folding.fold_batch_norm(variables)
  if count == 0:
    raise ValueError(f"fold_batch_norm: the {architecture!r} network's variables hold no "
                     "convolution + BatchNorm pair of a FiLM-EfficientNet")
  network = network.clone(fold_batch_norm=True)
  check_variables(network, config, folded)
  return network, folded


class SequencePolicy:
  """Batched, cached RT-1 inference (original: ``SequencePolicy``).

  Args:
    config: the full config (``name``, ``model`` with ``image_height``/``image_width``).
    variables: ``{"params": ..., "batch_stats": ...}`` of the config's network.
    dtype: computation dtype override, ``"float32"`` or ``"bfloat16"`` (None: the config's).
    fold_batch_norm: fold the EfficientNet's BatchNorms into its convolutions
      (``film_efficientnet.batch_norm_folding``): the same logits up to float rounding, one
      normalisation pass fewer per convolution. ``variables`` stay the config's (unfolded);
      ``self.variables`` are the folded ones. Networks without a FiLM-EfficientNet (BC-Z-like,
      Gato-like) have nothing to fold and are refused.

  Attributes:
    config, variables, network, image_shape ((H, W, 3) the policy expects),
    observation_spec (``specs.rt1_observation_spec`` at ``image_shape``).
    action_spec: the action spec the network decodes into, every action is clipped to: the
      released RT-1 spec (``specs.rt1_action_spec``), with ``world_vector`` in
      [-bound, bound] where the model sets ``world_vector_bound`` (RT-1-X: 2, as the released
      RT-1-X acts). A config edited to widen a range is refused on load by the policy's
      integrity record (``checkpoints.policy_format``), not by this clip.
  """

  def __init__(self, config: ml_collections.ConfigDict | Mapping[str, Any], variables: Mapping[str, Any],
               dtype: str | None = None, fold_batch_norm: bool = False):
    if "model" not in config:
      raise ValueError(f"config has no 'model' field (keys: {list(config)})")
    if "params" not in variables:
      raise ValueError(f"variables have no 'params' collection (got {list(variables)})")
    config = ml_collections.ConfigDict(
        config.to_dict() if isinstance(config, ml_collections.ConfigDict) else config)
    if dtype is not None:
      models.compute_dtype(dtype)  # validates the name
      config.model.dtype = dtype
    self.config = config
    self.network: TransformerNetwork = models.build_network(config.model)
    variables = {"params": variables["params"], "batch_stats": variables.get("batch_stats", {})}
    check_variables(self.network, config, variables)
    if fold_batch_norm:
      self.network, variables = fold_network(self.network, variables, config)
    self.variables = jax.device_put(variables)
    self.image_shape = (int(config.model.image_height), int(config.model.image_width), 3)
    self.observation_spec = specs.rt1_observation_spec(*self.image_shape[:2])
    self.action_spec = self.network.action_tokenizer.action_spec
    self._jit_apply = jax.jit(self.apply)

  @functools.cached_property
  def cast_variables(self) -> Mapping[str, Any]:
    """``variables`` with each parameter that the step only ever casts to the compute dtype
    stored in it (``parameter_casting.cast_consumed_parameters``, computed on first use): pass
    them to :meth:`apply` or :meth:`policy_fn` and the casts happen once, not in every step,
    with the same actions bit for bit. For a float32 policy, ``variables`` itself.

    An inference lever of issue 20, not the default: on this project's 2-core CPU the rt1
    bfloat16 step at batch 1 ran 5-8% slower with them (71 fewer thunks of ~1,490);
    ``benchmarks/policy_latency.py --parameter_cast=in_step,once`` times both."""
    dtype = models.compute_dtype(self.config.model.dtype)
    if dtype == jnp.float32:
      return self.variables
    example = (self.initial_state(1), random_observation(self, 1))
    return jax.device_put(parameter_casting.cast_consumed_parameters(
        self.apply, self.variables, example, dtype))

  @property
  def time_sequence_length(self) -> int:
    return self.network.time_sequence_length

  def initial_state(self, batch_size: int) -> NetworkState:
    """The state before every episode's first frame: empty caches, ``seq_idx`` 0."""
    if batch_size < 1:
      raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    return self.network.initial_state(batch_size)

  def check_observation(self, observation: Observation, batch_size: int | None = None) -> None:
    """Raises a ValueError/KeyError naming the problem if ``observation`` is not a batch [B]
    of ``observation_spec`` (uint8 images of ``image_shape``, 512-d embeddings)."""
    hint = (" (the policy's image size; resize first: resize_images, or "
            "policy_fn(image_size=...))")
    (batch,) = specs.check_observation(observation, self.observation_spec, 1,
                                       hints={"image": hint})
    if batch_size is not None and batch != batch_size:
      raise ValueError(f"observation has batch {batch}, the state has {batch_size}")

  def apply(self, variables: Mapping[str, Any], state: NetworkState, observation: Observation
            ) -> tuple[Actions, NetworkState, dict[str, jax.Array]]:
    """Pure step with explicit variables (for use inside the caller's jit/scan):
    (actions clipped to ``action_spec``, new state, {"action_logits" [B, A, V],
    "action_tokens" [B, A]})."""
    actions, state, info = self.network.apply(variables, observation, state,
                                              method="infer_step")
    return clip_to_spec(actions, self.action_spec), state, info

  def step_with_info(self, state: NetworkState, observation: Observation
                     ) -> tuple[Actions, NetworkState, dict[str, jax.Array]]:
    """:meth:`step` plus the step's action logits and tokens."""
    self.check_observation(observation, batch_size=state["seq_idx"].shape[0])
    return self._jit_apply(self.variables, state, observation)

  def step(self, state: NetworkState, observation: Observation
           ) -> tuple[Actions, NetworkState]:
    """One control step of a batch: (action dict [B, ...] in the RT-1 action spec, state)."""
    actions, state, _ = self.step_with_info(state, observation)
    return actions, state

  def policy_fn(self, image_size: tuple[int, int] | None = None,
                variables: Mapping[str, Any] | None = None) -> PolicyFn:
    """The simulator's ``policy_fn(policy_state, observation, rng) -> (actions, state)``.

    Args:
      image_size: (H, W) of the images the caller will pass when it is not the policy's
        (e.g. the simulator's render size); they are resized to the policy's size.
      variables: the variables to use (default: the policy's own); pass the traced
        variables of an enclosing ``jit`` so they are an argument, not a compiled constant.
    """
    height, width = self.image_shape[:2]
    expected = tuple(image_size) if image_size is not None else (height, width)

    def fn(policy_state: NetworkState, observation: Observation, rng: jax.Array
           ) -> tuple[Actions, NetworkState]:
      del rng  # RT-1 decodes greedily (argmax), like the original.
      image = observation["image"]
      if tuple(image.shape[-3:-1]) != expected:
        raise ValueError(f"policy_fn: expected images of {expected}, got {image.shape}")
      obs = {"image": resize_images(image, height, width),
             "natural_language_embedding": observation["natural_language_embedding"]}
      self.check_observation(obs)
      actions, new_state, _ = self.apply(
          self.variables if variables is None else variables, policy_state, obs)
      return actions, new_state

    return fn


def random_observation(policy: SequencePolicy, batch: int = 1, seed: int = 0
                       ) -> dict[str, jax.Array]:
  """A random observation batch [``batch``] of ``specs.rt1_observation_spec`` at the policy's
  ``image_shape`` (``specs.random_values``: uniform uint8 images, standard-normal embeddings)
  from ``seed``."""
  spec = specs.rt1_observation_spec(*policy.image_shape[:2])
  values = specs.random_values(spec, (batch,), np.random.default_rng(seed))
  return {key: jnp.asarray(value) for key, value in values.items()}


def load_policy(path_or_workdir: str | os.PathLike, step: int | str | None = None,
                dtype: str | None = None, fold_batch_norm: bool = False) -> SequencePolicy:
  """A :class:`SequencePolicy` from a converted-policy directory or a training workdir.

  Args:
    path_or_workdir: a folder with ``config.json`` + ``variables/`` (written by
      ``policy_format.save_policy``: the converters, exports) or a training workdir
      (restored with ``sequence_agent.checkpointing.restore_policy_variables``).
    step: the workdir step to restore: a number, "latest" (None) or "best"; must be None for a
      converted-policy directory, which holds one step.
    dtype: computation dtype override (``"float32"`` / ``"bfloat16"``).
    fold_batch_norm: fold the EfficientNet's BatchNorms into its convolutions
      (:class:`SequencePolicy`).
  """
  from robotics_transformer.checkpoints import policy_format
  path = os.fspath(path_or_workdir)
  if not os.path.isdir(path):
    raise FileNotFoundError(f"load_policy: {path!r} is not a folder (expected a converted "
                            "policy directory or a training workdir)")
  # Both folders hold a config.json; a converted policy has variables/, a workdir checkpoints/.
  if os.path.isdir(os.path.join(path, policy_format.VARIABLES_DIR)):
    if step is not None:
      raise ValueError(f"load_policy: {path} is a converted policy (one step); step={step} "
                       "applies to training workdirs only")
    config, variables = policy_format.load_policy_variables(path)
  else:
    try:
      from robotics_transformer.sequence_agent import checkpointing
    except ImportError as e:
      raise FileNotFoundError(
          f"load_policy: {path} has no {policy_format.VARIABLES_DIR}/ (not a converted "
          f"policy) and training checkpoints cannot be read here ({e})") from e
    config, variables = checkpointing.restore_policy_variables(path, step=step)
  try:
    return SequencePolicy(config, variables, dtype=dtype, fold_batch_norm=fold_batch_norm)
  except VariableMismatchError as e:
    where = path if step is None else f"{path} (step {step})"
    raise VariableMismatchError(f"load_policy: {where}: {e}") from None
