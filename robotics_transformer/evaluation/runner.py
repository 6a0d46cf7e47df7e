"""Batched evaluation episodes: reset N worlds, run an agent inside one jitted
``jax.lax.scan`` (``sim.rollout.rollout``), judge every world (:mod:`.outcomes`).

:class:`EpisodeRunner` compiles once per (env, agent functions, step count) and then runs
any number of episodes in batches of the env's ``num_worlds`` (the last batch is padded with
repeats of its first task and the padding dropped).
"""

from __future__ import annotations

import functools
from collections.abc import Container, Iterable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import tqdm

from robotics_transformer.evaluation.agents import Agent
from robotics_transformer.evaluation.outcomes import episode_outcomes
from robotics_transformer.sim import rollout as rollout_lib
from robotics_transformer.sim import video as video_lib
from robotics_transformer.sim.env import ClassroomEnv


def episode_steps(env: ClassroomEnv, task_ids: Sequence[int], max_steps: int | None) -> int:
  """Scan length: the longest step limit among ``task_ids``.

  ``max_steps`` (None: not given) is only checked, never used to cut episodes: a cap below a
  task's own step limit would judge that task's episodes before the task allows them to end
  (and before they settle), so it raises instead.
  """
  limits = np.asarray(env.table.step_limit)[np.asarray(task_ids)]
  limit = int(np.max(limits))
  if max_steps is not None:
    if max_steps < 1:
      raise ValueError(f"max_steps must be >= 1 (or None: the tasks' step limits), got "
                       f"{max_steps}")
    if max_steps < limit:
      longest = env.tasks[int(np.asarray(task_ids)[np.argmax(limits)])]
      raise ValueError(
          f"max_steps={max_steps} is below the longest step limit of the planned tasks, "
          f"{limit} ({longest.skill.label}: {longest.instruction!r}); an evaluation never "
          f"cuts an episode short of its task's limit: pass max_steps=None (or >= {limit})")
  return limit


def batch_keys(rng: jax.Array, num_worlds: int) -> tuple[jax.Array, jax.Array, jax.Array]:
  """(per-world reset keys [N], agent-init key, rollout key) of one batch's key."""
  k_reset, k_init, k_roll = jax.random.split(rng, 3)
  return jax.random.split(k_reset, num_worlds), k_init, k_roll


def episode_reset_keys(rng: jax.Array, num_episodes: int, num_worlds: int) -> np.ndarray:
  """uint32 [num_episodes, 2] key data of the reset key each episode of
  :meth:`EpisodeRunner.run` gets (batch b: ``fold_in(rng, b)``, world w of it)."""
  rows = []
  for b, start in enumerate(range(0, num_episodes, num_worlds)):
    keys = batch_keys(jax.random.fold_in(rng, b), num_worlds)[0]
    rows.append(np.asarray(jax.random.key_data(keys))[:num_episodes - start])
  return np.concatenate(rows) if rows else np.zeros((0, 2), np.uint32)


def _run_batch(env: ClassroomEnv, init, act, num_steps: int, record_images: bool,
               params: Any, rng: jax.Array, task_ids: jax.Array):
  reset_keys, k_init, k_roll = batch_keys(rng, env.num_worlds)
  initial = env.reset(reset_keys, task_ids)
  agent_state = init(params, initial, k_init)

  def act_with_params(state, env_state, key):
    return act(params, state, env_state, key)

  final, _, trajectory = rollout_lib.rollout(env, act_with_params, agent_state, initial, k_roll,
                                             num_steps, record_images)
  outcome = episode_outcomes(env, initial, final)
  outcome["length"] = rollout_lib.episode_lengths(trajectory)
  frames = {"image": trajectory["image"], "active": trajectory["active"],
            "final_image": final.image} if record_images else None
  return outcome, frames


@functools.lru_cache(maxsize=1)
def _compiled_batch(env: ClassroomEnv, init, act, num_steps: int, record_images: bool):
  # The parameters are an argument of the program, so a runner for a later checkpoint of the
  # same agent (same env and functions) reuses the last runner's compiled program instead of
  # compiling the whole rollout again. One is kept (it holds its env).
  return jax.jit(functools.partial(_run_batch, env, init, act, num_steps, record_images))


class EpisodeRunner:
  """Runs ``agent`` on ``env`` for ``num_steps`` control steps per episode.

  A runner built with the same env (object), agent functions (``agent.init``, ``agent.act``:
  e.g. ``dataclasses.replace(agent, params=new)``), ``num_steps`` and ``record_images`` as
  the last one built shares its compiled program: only the parameters differ.

  Args:
    env: the simulator (its ``num_worlds`` is the batch).
    agent: the agent.
    num_steps: scan length (see :func:`episode_steps`).
    record_images: keep every step's image (needed for videos; costs memory).
  """

  def __init__(self, env: ClassroomEnv, agent: Agent, num_steps: int,
               record_images: bool = False):
    self.env, self.agent, self.num_steps = env, agent, int(num_steps)
    self.record_images = bool(record_images)
    self._batch = _compiled_batch(env, agent.init, agent.act, self.num_steps,
                                  self.record_images)

  def run(self, task_ids: Sequence[int], rng: jax.Array, video_episodes: Iterable[int] = (),
          progress: str | None = None, batches: Container[int] | None = None
          ) -> tuple[dict[str, np.ndarray], dict[int, np.ndarray]]:
    """Runs one episode per entry of ``task_ids`` (indices into ``env.tasks``).

    Args:
      task_ids: the episodes' tasks.
      rng: a JAX key; batch b uses ``fold_in(rng, b)`` (results depend on ``num_worlds``;
        :func:`episode_reset_keys` lists every episode's reset key).
      video_episodes: episode indices whose frames to return (needs ``record_images``).
      progress: tqdm description (None: no bar).
      batches: run only these batch indices (None: all); each still uses
        ``fold_in(rng, b)``, so its episodes come out as in a full run (a share of the
        episodes for one process of several: ``evaluation.core.shard_batches``).

    Returns:
      (outcomes: numpy [E'] arrays of :func:`episode_outcomes` plus ``length``, over the
      E' episodes of the batches run, in order, and ``task_id`` of all E episodes,
      videos: episode index -> uint8 frames [T, H, W, 3]).
    """
    task_ids = np.asarray(task_ids, np.int32)
    video_episodes = set(video_episodes)
    if video_episodes and not self.record_images:
      raise ValueError("video_episodes needs an EpisodeRunner with record_images=True")
    n = self.env.num_worlds
    chunks: list[dict[str, np.ndarray]] = []
    videos: dict[int, np.ndarray] = {}
    starts = range(0, len(task_ids), n)
    for b, start in enumerate(tqdm.tqdm(starts, desc=progress, disable=progress is None,
                                        unit="batch")):
      if batches is not None and b not in batches:
        continue
      ids = task_ids[start:start + n]
      padded = np.concatenate([ids, np.full(n - len(ids), ids[0], np.int32)])
      outcome, frames = self._batch(self.agent.params, jax.random.fold_in(rng, b),
                                    jnp.asarray(padded))
      chunks.append({k: np.asarray(v)[:len(ids)] for k, v in outcome.items()})
      wanted = [w for w in range(len(ids)) if start + w in video_episodes]
      host = jax.device_get(frames) if wanted else None
      for world in wanted:
        videos[start + world] = video_lib.episode_frames(
            host, world, final_image=host["final_image"][world])
    if not chunks:
      return {"task_id": task_ids}, videos
    results = {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]}
    results["task_id"] = task_ids
    return results, videos
