"""The embedded default's demo dataset: generated once into a cache folder, then reused.

Prepared by the training CLI (``robotics_transformer.train``) before it calls the training
loop, which only reads the datasets its config names (``train_lib`` never reaches the
simulator or the RLDS writer).

``with_demo_dataset(config)`` makes the dataset if absent (progress bar; resumable, so an
interrupted generation continues) and returns a copy of ``config`` whose ``data.datasets`` is
just it, holding out the paper's unseen instructions (``data.config.with_classroom_holdout``).
The cache folder name carries a fingerprint of the generation settings, so changing
them makes a new dataset instead of reusing a different one.

Sources (``config.demo_data.source``):

- ``"sim"``: scripted-expert demonstrations of the simulator's ``sim_eval.suite`` tasks at the
  model's image size (``robotics_transformer.sim.collect.collect_demos``, ``world_vector``
  labelled as ``demo_data.labels``), with the instruction embeddings the simulated evaluation
  uses;
- ``"synthetic"``: synthetic episodes in the fractal schema
  (``robotics_transformer.data.synthetic``; seconds to make, nothing to learn for the
  simulator; used by tests).
"""

from __future__ import annotations

import copy
import hashlib
import json
import os

import jax
import ml_collections

from robotics_transformer import multihost
from robotics_transformer.data import config as data_config

GENERATOR_VERSION = 2  # 2: sim demos labelled by demo_data.labels
COMPLETE_MARKER = "complete.json"  # written after the last episode
SOURCES = ("sim", "synthetic")
SYNTHETIC_INSTRUCTIONS = ("pick coke can", "move apple near sponge", "open top drawer")


def demo_dataset_name(config: ml_collections.ConfigDict) -> str:
  demo = config.demo_data
  settings = {"v": GENERATOR_VERSION, "source": demo.source, "episodes": demo.num_episodes,
              "height": config.data.image_height, "width": config.data.image_width}
  if demo.source == "sim":
    settings.update(tasks=config.sim_eval.suite, encoder=config.sim_eval.encoder,
                    seed=demo.seed, num_worlds=demo.num_worlds, labels=demo.labels)
    if demo.schedule != "tasks":  # left out by default: cached sets keep their names
      settings["schedule"] = demo.schedule
  else:
    settings.update(steps=demo.steps_per_episode, instructions=SYNTHETIC_INSTRUCTIONS)
  digest = hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:10]
  return f"rt1_demo_{demo.source}_{digest}"


def _generate(config: ml_collections.ConfigDict, out_dir: str) -> str:
  demo = config.demo_data
  height, width = config.data.image_height, config.data.image_width
  if demo.source == "sim":
    from robotics_transformer.sim import collect  # pylint: disable=g-import-not-at-top
    result = collect.collect_demos(
        out_dir, collect.parse_tasks(config.sim_eval.suite), demo.num_episodes,
        num_worlds=demo.num_worlds, height=height, width=width, seed=demo.seed,
        encoder=config.sim_eval.encoder, labels=demo.labels,
        schedule=demo.schedule, progress=True)
    return result.dataset_dir
  if demo.source == "synthetic":
    from robotics_transformer.data import synthetic  # pylint: disable=g-import-not-at-top
    return synthetic.write_synthetic_dataset(
        out_dir, "synthetic_demos", num_episodes=demo.num_episodes,
        steps_per_episode=demo.steps_per_episode, image_shape=(height, width, 3),
        instructions=SYNTHETIC_INSTRUCTIONS, seed=demo.seed, progress=True)
  raise ValueError(f"demo_data.source must be one of {SOURCES}, got {demo.source!r}")


def _cached_or_generated(config: ml_collections.ConfigDict, out_dir: str) -> str:
  marker = os.path.join(out_dir, COMPLETE_MARKER)
  if os.path.isfile(marker):
    with open(marker) as f:
      return json.load(f)["folder"]
  folder = _generate(config, out_dir)
  with open(marker + ".tmp", "w") as f:
    json.dump({"folder": folder}, f)
  os.replace(marker + ".tmp", marker)
  return folder


def with_demo_dataset(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """A copy of ``config`` training on the demo set (generated into the cache if absent)."""
  out_dir = os.path.join(os.path.expanduser(config.demo_data.cache_dir),
                         demo_dataset_name(config))
  # Multi-process: process 0 generates while the others wait, so processes sharing the cache
  # folder never write it concurrently; a process whose cache is not shared (another host)
  # then generates its own identical copy.
  if jax.process_index() == 0:
    folder = _cached_or_generated(config, out_dir)
  multihost.barrier("demo_data:" + out_dir)
  if jax.process_index() != 0:
    folder = _cached_or_generated(config, out_dir)
  config = copy.deepcopy(config)
  config.data.datasets = ml_collections.ConfigDict({
      "demo": data_config.dataset_config(folder, train_split=config.demo_data.train_split,
                                         eval_split=config.demo_data.eval_split)})
  # Classroom demos: the paper's unseen instructions never reach a training batch.
  with config.unlocked():
    config.data = data_config.with_classroom_holdout(config.data)
  return config
