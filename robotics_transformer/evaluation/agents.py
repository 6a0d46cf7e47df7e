"""What drives the simulator during an evaluation: an RT-1 policy, a plain ``policy_fn``, the
scripted expert, or a random policy (no TF counterpart: the original evaluates on robots).

An :class:`Agent` is pure functions of explicit parameters, so the evaluation's jitted scan
takes the parameters (e.g. RT-1's variables) as an argument instead of baking them into the
compiled program:

- ``init(params, env_state, rng) -> agent_state`` at the start of an episode,
- ``act(params, agent_state, env_state, rng) -> (action_dict, agent_state)`` every step.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from robotics_transformer import specs
from robotics_transformer.sequence_agent.sequence_policy import SequencePolicy
from robotics_transformer.sim.env import ClassroomEnv, EnvState

InitFn = Callable[[Any, EnvState, jax.Array], Any]
# ``act(params, agent_state, env_state, rng)``; with ``params`` bound it is the act function
# the rollout drives (``sim.rollout.ActFn``).
AgentActFn = Callable[[Any, Any, EnvState, jax.Array], tuple[dict[str, jax.Array], Any]]


@dataclasses.dataclass(frozen=True)
class Agent:
  """A named agent: ``params`` (a pytree, passed to the jitted rollout), ``init``, ``act``."""
  name: str
  params: Any
  init: InitFn
  act: AgentActFn


def _num_worlds(env_state: EnvState) -> int:
  return env_state.task_id.shape[0]


def policy_agent(policy: SequencePolicy, image_size: tuple[int, int],
                 name: str = "rt1") -> Agent:
  """RT-1 (:class:`SequencePolicy`) reading the simulator's images of ``image_size`` (H, W),
  resized to the policy's size when they differ."""
  def act(params, agent_state, env_state, rng):
    fn = policy.policy_fn(image_size=image_size, variables=params)
    return fn(agent_state, env_state.observation, rng)

  return Agent(name, policy.variables,
               lambda params, env_state, rng: policy.initial_state(_num_worlds(env_state)),
               act)


def policy_fn_agent(policy_fn: specs.PolicyFn, initial_state: Callable[[int], Any],
                    name: str = "policy") -> Agent:
  """Any policy in the simulator interface ``policy_fn(state, observation, rng)``;
  ``initial_state(num_worlds)`` gives its state at an episode start."""
  return Agent(name, None,
               lambda params, env_state, rng: initial_state(_num_worlds(env_state)),
               lambda params, state, env_state, rng: policy_fn(state, env_state.observation,
                                                               rng))


def expert_agent(env: ClassroomEnv, noise: bool = True, name: str = "scripted expert"
                 ) -> Agent:
  """The simulator's scripted expert (privileged state; the demonstrations' source)."""
  from robotics_transformer.sim.experts import ScriptedExpert
  expert = ScriptedExpert(env, noise=noise)
  return Agent(name, None,
               lambda params, env_state, rng: expert.init(env_state, rng),
               lambda params, state, env_state, rng: expert.act(state, env_state, rng))


def random_action(rng: jax.Array, num_worlds: int) -> dict[str, jax.Array]:
  """Uniform arm actions within the RT-1 spec bounds; the base stays still and the episode
  never terminates early (a random terminate would end most episodes in ~3 steps)."""
  spec = specs.rt1_action_spec()
  keys = jax.random.split(rng, len(spec))
  action = {}
  for key, (name, s) in zip(keys, sorted(spec.items())):
    shape = (num_worlds, *s.shape)
    if s.is_discrete:
      action[name] = jnp.zeros(shape, jnp.int32).at[:, 1].set(1)
    elif name.startswith("base_"):
      action[name] = jnp.zeros(shape, jnp.float32)
    else:
      action[name] = jax.random.uniform(key, shape, jnp.float32, s.minimum, s.maximum)
  return action


def _random_init(params, env_state, rng):
  return ()


def _random_act(params, state, env_state, rng):
  return random_action(rng, _num_worlds(env_state)), state


def random_agent(name: str = "random policy") -> Agent:
  """:func:`random_action` every step (the lower reference row). Every random agent has the
  same functions, so evaluations of them share one compiled rollout
  (:class:`~.runner.EpisodeRunner`)."""
  return Agent(name, None, _random_init, _random_act)
