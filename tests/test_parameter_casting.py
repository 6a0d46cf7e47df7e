"""sequence_agent.parameter_casting: which leaves a step only casts, and that storing them in
the compute dtype leaves the step's results bit for bit the same (the float32-stored policy
is the reference)."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from robotics_transformer import configs, models
from robotics_transformer.sequence_agent import parameter_casting
from robotics_transformer.sequence_agent.sequence_policy import SequencePolicy, random_observation


def test_only_leaves_used_through_casts_to_the_dtype_are_marked():
  def fn(v, x):
    kernel = v["kernel"].astype(jnp.bfloat16)        # only cast: marked
    mixed = v["mixed"].astype(jnp.bfloat16) + v["mixed"].sum()   # also used in float32
    half = v["half"].astype(jnp.float16)             # cast to another dtype
    return (x.astype(jnp.bfloat16) @ kernel).sum() + mixed.sum() + half.sum() + v["raw"], v["out"]

  variables = {"kernel": jnp.ones((3, 2)), "mixed": jnp.ones(2), "half": jnp.ones(2),
               "raw": jnp.ones(()), "out": jnp.ones(2), "unused": jnp.ones(2)}
  flags = parameter_casting.cast_only_leaves(fn, variables, (jnp.ones((4, 3)),), jnp.bfloat16)
  names = sorted(variables)  # jax.tree_util orders dict leaves by key
  assert dict(zip(names, flags)) == {"half": False, "kernel": True, "mixed": False,
                                     "out": False, "raw": False, "unused": False}
  cast = parameter_casting.cast_consumed_parameters(fn, variables, (jnp.ones((4, 3)),),
                                                    jnp.bfloat16)
  assert cast["kernel"].dtype == jnp.bfloat16
  assert all(cast[k].dtype == jnp.float32 for k in names if k != "kernel")


def test_a_flax_module_computing_in_bfloat16_gives_the_same_bits():
  model = nn.Sequential([nn.Dense(16, dtype=jnp.bfloat16), nn.LayerNorm(dtype=jnp.bfloat16),
                         nn.Dense(4, dtype=jnp.bfloat16)])
  x = jax.random.normal(jax.random.key(0), (8, 5))
  variables = model.init(jax.random.key(1), x)
  cast = parameter_casting.cast_consumed_parameters(model.apply, variables, (x,), jnp.bfloat16)
  dtypes = {jax.tree_util.keystr(path): leaf.dtype
            for path, leaf in jax.tree_util.tree_leaves_with_path(cast)}
  assert any(d == jnp.bfloat16 for d in dtypes.values())
  np.testing.assert_array_equal(np.asarray(model.apply(cast, x), np.float32),
                                np.asarray(model.apply(variables, x), np.float32))


@pytest.fixture(scope="module")
def tiny_policy():
  config = configs.get_config("tiny")
  network = models.build_network(config.model)
  variables = jax.jit(lambda r: models.init_variables(network, config.model, r))(
      jax.random.PRNGKey(0))
  return SequencePolicy(config, variables, dtype="bfloat16")


def test_the_bfloat16_policy_with_cast_parameters_gives_the_same_bits(tiny_policy):
  policy = tiny_policy
  stored = jax.tree_util.tree_leaves(policy.variables)
  cast = jax.tree_util.tree_leaves(policy.cast_variables)
  assert all(leaf.dtype == jnp.float32 for leaf in stored)   # the policy's own stay float32
  n_cast = sum(leaf.dtype == jnp.bfloat16 for leaf in cast)
  assert 0 < n_cast < len(cast)    # kernels cast; batch-norm statistics and the like not
  state_a = state_b = policy.initial_state(2)
  step = jax.jit(policy.apply)
  for t in range(4):  # a few steps, so the image-token cache is read back too
    obs = random_observation(policy, 2, seed=t)
    actions_a, state_a, info_a = step(policy.variables, state_a, obs)
    actions_b, state_b, info_b = step(policy.cast_variables, state_b, obs)
    np.testing.assert_array_equal(np.asarray(info_a["action_logits"], np.float32),
                                  np.asarray(info_b["action_logits"], np.float32))
    for a, b in zip(jax.tree_util.tree_leaves((actions_a, state_a)),
                    jax.tree_util.tree_leaves((actions_b, state_b))):
      np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_a_float32_policy_has_nothing_to_cast():
  config = configs.get_config("tiny")
  network = models.build_network(config.model)
  variables = jax.jit(lambda r: models.init_variables(network, config.model, r))(
      jax.random.PRNGKey(0))
  policy = SequencePolicy(config, variables)
  assert policy.cast_variables is policy.variables
