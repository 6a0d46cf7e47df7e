"""Episodes as one ``jax.lax.scan``: a policy (or the scripted expert) drives the env.

An agent is driven here by its act function (:data:`ActFn`), ``act(agent_state, env_state,
rng) -> (action, agent_state)``; a policy in the project's interface (``specs.PolicyFn``),
``policy_fn(policy_state, observation, rng) -> (action, policy_state)``, becomes one with
:func:`from_policy_fn` (it sees only the observation).

:func:`rollout` returns the trajectory with a leading time axis: at step t the observation
the agent saw, the action it took and ``active[t]`` (False once the world's episode has
ended, so steps after the end are padding). A world's episode is the steps with
``active`` True; its last one is the step whose action ended it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from robotics_transformer.sim.env import ClassroomEnv, EnvState
from robotics_transformer.specs import PolicyFn

# An agent's act function, ``act(agent_state, env_state, rng) -> (action, agent_state)``: what
# drives the env here (evaluation.agents.Agent.act with its params bound is one).
ActFn = Callable[[Any, EnvState, jnp.ndarray], tuple[dict[str, jnp.ndarray], Any]]


def from_policy_fn(policy_fn: PolicyFn) -> ActFn:
  """Wraps a policy that reads only ``env_state.observation``."""
  def act(policy_state, env_state: EnvState, rng):
    return policy_fn(policy_state, env_state.observation, rng)
  return act


def rollout(env: ClassroomEnv, act: ActFn, agent_state: Any, env_state: EnvState,
            rng: jnp.ndarray, num_steps: int, record_images: bool = True,
            record: Callable[[EnvState], dict[str, jnp.ndarray]] | None = None,
            stop_when_done: bool = False,
            record_agent: Callable[[Any], dict[str, jnp.ndarray]] | None = None
            ) -> tuple[EnvState, Any, dict[str, Any]]:
  """Runs ``num_steps`` control steps of every world (call it inside ``jax.jit`` with
  ``env``, ``act``, ``num_steps``, ``record_images``, ``record``, ``stop_when_done`` and
  ``record_agent`` fixed).

  With ``stop_when_done`` the loop (a ``jax.lax.while_loop``) stops as soon as every world's
  episode has ended; the trajectory keeps its [num_steps, ...] shape and the steps not run are
  zeros (``active`` False). Otherwise a ``jax.lax.scan`` always runs ``num_steps`` steps
  (constant cost, what benchmarks want).

  Returns:
    (final env state, final agent state, trajectory) where trajectory holds, per step t
    ([T, N, ...]): ``image`` (if ``record_images``), ``action`` (dict), ``active``,
    ``step`` (the env's step counter before the action), ``record(state)`` under "record"
    (if given; computed on the state the agent saw), ``record_agent(agent_state)`` under
    "agent_record" (if given; the agent's state after it acted, e.g. an expert's intended
    action) and, after the action, ``done`` and ``success``.
  """
  def body(carry, key):
    state, agent = carry
    action, agent = act(agent, state, key)
    following = env.step(state, action)
    out = {"action": action, "active": ~state.done, "step": state.step,
           "done": following.done, "success": following.success}
    if record_images:
      out["image"] = state.image
    if record is not None:
      out["record"] = record(state)
    if record_agent is not None:
      out["agent_record"] = record_agent(agent)
    return (following, agent), out

  keys = jax.random.split(rng, num_steps)
  if not stop_when_done:
    (state, agent_state), trajectory = jax.lax.scan(body, (env_state, agent_state), keys)
    return state, agent_state, trajectory

  step_shapes = jax.eval_shape(lambda c, k: body(c, k)[1], (env_state, agent_state), keys[0])
  buffers = jax.tree.map(lambda s: jnp.zeros((num_steps, *s.shape), s.dtype), step_shapes)

  def unfinished(loop):
    t, (state, _), _ = loop
    return (t < num_steps) & ~jnp.all(state.done)

  def advance(loop):
    t, carry, buffers = loop
    carry, out = body(carry, keys[t])
    buffers = jax.tree.map(lambda b, o: jax.lax.dynamic_update_index_in_dim(b, o, t, 0),
                           buffers, out)
    return t + 1, carry, buffers

  _, (state, agent_state), trajectory = jax.lax.while_loop(
      unfinished, advance, (jnp.int32(0), (env_state, agent_state), buffers))
  return state, agent_state, trajectory


def episode_lengths(trajectory: dict[str, Any]) -> jnp.ndarray:
  """[N] number of steps in each world's episode."""
  return jnp.sum(trajectory["active"], axis=0)
