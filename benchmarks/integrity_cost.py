"""Cost of the integrity checks on this machine's CPU: checkpoint checksums and the dataset
validation pass (docs/checkpoint_design.md "Checksums", docs/data_pipeline.md "Validation pass").

    python benchmarks/integrity_cost.py [--model=tiny] [--episodes=40] [--steps=43] [--out=FILE]

1. ``checkpointing.item_checksums`` (CRC-32C) and ``digest.tree_digest`` (sha256, a policy's
   record) of the train state of ``--model`` (its real parameter shapes; Adam moments filled)
   and the Orbax save of the same state, for comparison.
2. ``validation.validate_source`` over a synthetic fractal-schema dataset of ``--episodes`` x
   ``--steps`` 256 x 320 JPEG frames (fractal's image size; its mean episode is ~43 steps), with
   the time the training reads take to decode the same frames.
"""

from __future__ import annotations

import concurrent.futures
import datetime
import os
import platform
import sys
import tempfile
import time

import jax
import numpy as np
from absl import flags

from robotics_transformer import cli

from records import publish

_MODEL = flags.DEFINE_string("model", "tiny", "Model config whose train state is checksummed.")
_EPISODES = flags.DEFINE_integer("episodes", 40, "Episodes of the synthetic dataset.")
_STEPS = flags.DEFINE_integer("steps", 43, "Steps per episode.")
_WORKERS = flags.DEFINE_integer("workers", 2, "Threads of the validation pass.")
_OUT = flags.DEFINE_string("out", None, "Write the record (markdown) to this file.")


def _best_of(fn, repeats: int = 3) -> float:
  times = []
  for _ in range(repeats):
    start = time.perf_counter()
    fn()
    times.append(time.perf_counter() - start)
  return min(times)


def checkpoint_cost(model: str) -> str:
  import optax  # pylint: disable=g-import-not-at-top
  from robotics_transformer import configs, models  # pylint: disable=g-import-not-at-top
  from robotics_transformer.checkpoints import digest  # pylint: disable=g-import-not-at-top
  from robotics_transformer.sequence_agent import checkpointing  # pylint: disable=g-import-not-at-top
  from robotics_transformer.sequence_agent import train_state  # pylint: disable=g-import-not-at-top
  config = configs.get_config(model)
  network = models.build_network(config.model)
  shapes = jax.eval_shape(lambda: models.init_variables(network, config.model,
                                                        jax.random.PRNGKey(0)))
  rng = np.random.default_rng(0)
  variables = jax.tree_util.tree_map(
      lambda s: rng.standard_normal(s.shape).astype(s.dtype), shapes)
  state = train_state.create_train_state(variables, optax.adam(1e-4), jax.random.PRNGKey(0))
  state = state.replace(opt_state=jax.tree_util.tree_map(
      lambda x: np.asarray(rng.standard_normal(x.shape), x.dtype)
      if np.issubdtype(x.dtype, np.floating) else x, state.opt_state))
  policy = {"params": state.params, "batch_stats": state.batch_stats}
  train = {"step": state.step, "opt_state": state.opt_state, "rng": state.rng}
  nbytes = sum(np.asarray(x).nbytes for x in jax.tree_util.tree_leaves((policy, train)))
  crc = _best_of(lambda: checkpointing.item_checksums({"policy": policy, "train": train}))
  sha = _best_of(lambda: digest.tree_digest(policy))
  policy_bytes = sum(np.asarray(x).nbytes for x in jax.tree_util.tree_leaves(policy))
  with tempfile.TemporaryDirectory() as workdir:
    saver = checkpointing.TrainCheckpointer(workdir, config, async_save=False)
    steps = iter(range(1, 100))

    def save():
      saver.save(state.replace(step=np.int32(next(steps))), {"position": 0})
      saver.wait()
    save_s = _best_of(save)
    saver.close()
  return (f"- {model}: params + batch_stats {policy_bytes / 1e6:.1f} MB, train state total "
          f"{nbytes / 1e6:.1f} MB\n"
          f"  - checkpoint checksums (crc32c, policy + train): {crc * 1e3:.0f} ms "
          f"({nbytes / crc / 1e6:.0f} MB/s); Orbax save (sync, incl. checksums) "
          f"{save_s * 1e3:.0f} ms\n"
          f"  - policy sha256 (integrity.json): {sha * 1e3:.0f} ms "
          f"({policy_bytes / sha / 1e6:.0f} MB/s)\n")


def validation_cost(episodes: int, steps: int, workers: int) -> str:
  from robotics_transformer.data import adapters, image_ops, synthetic, validation  # pylint: disable=g-import-not-at-top
  from robotics_transformer.data.sources import EpisodeSource  # pylint: disable=g-import-not-at-top
  with tempfile.TemporaryDirectory() as data_dir:
    folder = synthetic.write_synthetic_dataset(data_dir, "bench", num_episodes=episodes,
                                               steps_per_episode=steps,
                                               image_shape=(256, 320, 3))
    size = sum(os.path.getsize(os.path.join(folder, f)) for f in os.listdir(folder))
    source = EpisodeSource(folder, "train")
    with concurrent.futures.ThreadPoolExecutor(workers) as pool:
      seconds = _best_of(lambda: validation.validate_source(
          source, adapters.FRACTAL_ADAPTER, pool), 2)
    raw = source.read(0)
    source.close()
    frames = raw["steps/observation/image"]
    decode = _best_of(lambda: [image_ops.decode_image(f) for f in frames], 2) / len(frames)
  total = episodes * steps
  return (f"- validation pass: {episodes} episodes x {steps} steps of 256x320 JPEG "
          f"({size / 1e6:.0f} MB) with {workers} worker(s): {seconds:.2f} s = "
          f"{seconds / total * 1e3:.3f} ms/step, {size / seconds / 1e6:.0f} MB/s; decoding a "
          f"frame (what training does, once per epoch): {decode * 1e3:.2f} ms\n")


def main(argv: list[str]) -> None:
  del argv
  record = (f"#### integrity_cost: {datetime.date.today()}, {platform.processor() or 'cpu'} "
            f"({os.cpu_count()} cores), {jax.devices()[0].device_kind}; "
            f"`python {' '.join(sys.argv)}`\n\n"
            + checkpoint_cost(_MODEL.value)
            + validation_cost(_EPISODES.value, _STEPS.value, _WORKERS.value))
  publish(record, out=_OUT.value)


if __name__ == "__main__":
  cli.run(main)
