"""Measures the scripted experts' success rate per skill.

    python -m robotics_transformer.sim.check_experts --episodes_per_skill=48 --num_worlds=16 \\
        --out=/tmp/expert_success.json

For every skill, runs ``episodes_per_skill`` episodes of tasks drawn uniformly from the chosen
suite's tasks of that skill (each with its own seed), in batches of ``num_worlds`` worlds, for
the skill's step limit. Prints a table (successes / episodes, rate, a 95% Wilson interval, mean
episode length, how many ended by timeout) and writes it as JSON.
"""

from __future__ import annotations

import json
import math
import time

import jax
import jax.numpy as jnp
import numpy as np
import tqdm
from absl import flags

from robotics_transformer import cli
from robotics_transformer.stats import wilson_interval
from robotics_transformer.sim import suites as suites_lib
from robotics_transformer.sim.env import ClassroomEnv, EnvConfig
from robotics_transformer.sim.experts import ScriptedExpert
from robotics_transformer.sim.rollout import episode_lengths, rollout
from robotics_transformer.sim.tasks import STEP_LIMITS, Skill, parse_skill


def check_skill(env: ClassroomEnv, expert: ScriptedExpert, skill: Skill, episodes: int,
                seed: int, progress: tqdm.tqdm) -> dict:
  """Runs ``episodes`` expert episodes of ``skill``'s tasks; returns the counts."""
  candidates = np.asarray([i for i, t in enumerate(env.tasks) if t.skill is skill])
  if candidates.size == 0:
    raise ValueError(f"the suite has no task of skill {skill.label}")
  steps = STEP_LIMITS[skill]
  n = env.num_worlds

  @jax.jit
  def run(key, task_ids):
    state = env.reset(key, task_ids)
    agent = expert.init(state, jax.random.fold_in(key, 1))
    final, _, trajectory = rollout(env, expert.act, agent, state, jax.random.fold_in(key, 2),
                                   steps, record_images=False, stop_when_done=True)
    return final.success, final.done & ~final.terminated, episode_lengths(trajectory)

  rng = np.random.default_rng(seed)
  successes = timeouts = 0
  lengths = []
  failed = []
  for batch in range(math.ceil(episodes / n)):
    task_ids = rng.choice(candidates, size=n)
    key = jax.random.fold_in(jax.random.key(seed), batch)
    success, timeout, length = (np.asarray(x) for x in run(key, jnp.asarray(task_ids)))
    keep = min(n, episodes - batch * n)
    successes += int(success[:keep].sum())
    timeouts += int(timeout[:keep].sum())
    lengths += length[:keep].tolist()
    failed += [env.tasks[i].instruction for i, ok in zip(task_ids[:keep], success[:keep])
               if not ok]
    progress.update(keep)
  lo, hi = wilson_interval(successes, episodes)
  return {"skill": skill.label, "episodes": episodes, "successes": successes,
          "rate": successes / episodes, "ci95": [lo, hi], "timeouts": timeouts,
          "mean_length": float(np.mean(lengths)), "failed_instructions": failed}


def main(argv):
  del argv
  skills = [parse_skill(s) for s in _SKILLS.value]
  tasks = [t for level in suites_lib.suite(_SUITE.value).values() for t in level]
  env = ClassroomEnv(tasks, _WORLDS.value, EnvConfig(height=_IMAGE_SIZE.value[0],
                                                   width=_IMAGE_SIZE.value[1]))
  expert = ScriptedExpert(env)
  rows = []
  start = time.time()
  with tqdm.tqdm(total=_EPISODES.value * len(skills), desc="expert episodes") as progress:
    for skill in skills:
      rows.append(check_skill(env, expert, skill, _EPISODES.value, _SEED.value + int(skill),
                              progress))
  print(f"\n{'skill':15s} {'success':>9s} {'rate':>6s} {'95% CI':>15s} {'timeouts':>8s} "
        f"{'mean len':>8s}")
  for r in rows:
    print(f"{r['skill']:15s} {r['successes']:4d}/{r['episodes']:<4d} {r['rate']:6.1%} "
          f"[{r['ci95'][0]:5.1%}, {r['ci95'][1]:5.1%}] {r['timeouts']:8d} "
          f"{r['mean_length']:8.1f}")
  total = sum(r["successes"] for r in rows), sum(r["episodes"] for r in rows)
  print(f"{'all':15s} {total[0]:4d}/{total[1]:<4d} {total[0] / total[1]:6.1%}   "
        f"({time.time() - start:.0f} s, {_WORLDS.value} worlds, {jax.devices()[0].platform})")
  if _OUT.value:
    with open(_OUT.value, "w") as f:
      json.dump({"suite": _SUITE.value, "num_worlds": _WORLDS.value,
                 "image": list(_IMAGE_SIZE.value), "seed": _SEED.value,
                 "platform": jax.devices()[0].platform, "skills": rows}, f, indent=1)


if __name__ == "__main__":
  # Flags are defined only when run as a program: the sim CLIs share flag names, and
  # importing two of them in one process (pytest) would raise DuplicateFlagError.
  _EPISODES = flags.DEFINE_integer("episodes_per_skill", 32, "Episodes per skill.")
  _WORLDS = cli.define_num_worlds(16)
  _SUITE = flags.DEFINE_string("suite", "seen", "Suite whose tasks are drawn.")
  _SKILLS = flags.DEFINE_list("skills", [s.label for s in Skill], "Skills to check.")
  _IMAGE_SIZE = cli.define_image_size("64x80", "Render size.")
  _SEED = cli.define_seed(0, "Base seed.")
  _OUT = flags.DEFINE_string("out", None, "Write the table as JSON here.")
  cli.run(main)
