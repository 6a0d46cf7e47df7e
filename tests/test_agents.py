"""Reference agents: the random policy's actions lie in the RT-1 spec, never terminate and
vary; a policy_fn agent passes the observation and its own state through."""

import jax
import jax.numpy as jnp
import numpy as np

from robotics_transformer import specs
from robotics_transformer.evaluation import agents


class _FakeEnvState:
  def __init__(self, n):
    self.task_id = jnp.zeros(n, jnp.int32)
    self.observation = {"image": jnp.zeros((n, 4, 5, 3), jnp.uint8),
                        "natural_language_embedding": jnp.ones((n, 512))}


def test_random_action_in_spec():
  spec = specs.rt1_action_spec()
  a = agents.random_action(jax.random.key(0), 64)
  assert set(a) == set(spec)
  for key, s in spec.items():
    value = np.asarray(a[key])
    assert value.shape == (64, *s.shape)
    if s.is_discrete:
      np.testing.assert_array_equal(value, np.tile([0, 1, 0], (64, 1)))
    elif key.startswith("base_"):
      np.testing.assert_array_equal(value, 0)
    else:
      assert np.all(value >= s.minimum) and np.all(value <= s.maximum)
      assert value.std() > 0.1 * (np.max(s.maximum) - np.min(s.minimum)) / 4
  b = agents.random_action(jax.random.key(1), 64)
  assert not np.allclose(a["world_vector"], b["world_vector"])


def test_random_agent_and_policy_fn_agent():
  env_state = _FakeEnvState(3)
  agent = agents.random_agent()
  state = agent.init(agent.params, env_state, jax.random.key(0))
  action, _ = agent.act(agent.params, state, env_state, jax.random.key(1))
  assert action["world_vector"].shape == (3, 3)

  def policy_fn(count, observation, rng):
    return {"seen": observation["natural_language_embedding"][:, 0]}, count + 1
  agent = agents.policy_fn_agent(policy_fn, lambda n: jnp.zeros(n), name="counter")
  state = agent.init(agent.params, env_state, jax.random.key(0))
  action, state = agent.act(agent.params, state, env_state, jax.random.key(1))
  np.testing.assert_array_equal(np.asarray(state), [1, 1, 1])
  np.testing.assert_array_equal(np.asarray(action["seen"]), [1, 1, 1])
  assert agent.name == "counter"


def test_policy_agent_acts_with_the_params_it_is_given(tiny_config, tiny_variables):
  # An agent of policy A given policy B's variables acts as B does (B.step, its own jitted
  # apply): what lets evaluations of later checkpoints share A's compiled rollout.
  from robotics_transformer.sequence_agent.sequence_policy import SequencePolicy
  policy_a = SequencePolicy(tiny_config, tiny_variables)
  # B: A's parameters moved by noise (a new init would compile one program per parameter).
  rng = np.random.default_rng(7)
  params_b = jax.tree.map(lambda p: p + 0.1 * rng.standard_normal(p.shape).astype(p.dtype),
                          tiny_variables["params"])
  policy_b = SequencePolicy(tiny_config, {**tiny_variables, "params": params_b})
  h, w, _ = policy_a.image_shape
  observation = {
      "image": jax.random.randint(jax.random.key(0), (2, h, w, 3), 0, 256).astype(jnp.uint8),
      "natural_language_embedding": jax.random.normal(jax.random.key(1), (2, 512))}
  agent = agents.policy_agent(policy_a, (h, w))

  @jax.jit
  def act(params, observation):
    env_state = _FakeEnvState(2)
    env_state.observation = observation
    state = agent.init(params, env_state, jax.random.key(2))
    return agent.act(params, state, env_state, jax.random.key(3))[0]

  as_b = act(policy_b.variables, observation)
  as_a = act(policy_a.variables, observation)
  expected, _ = policy_b.step(policy_b.initial_state(2), observation)
  for key in expected:
    np.testing.assert_allclose(np.asarray(as_b[key]), np.asarray(expected[key]), atol=1e-5)
  assert any(not np.allclose(np.asarray(as_a[k]), np.asarray(as_b[k])) for k in as_b)
