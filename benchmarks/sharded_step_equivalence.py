"""Data-parallel check: the tiny RT-1 train step on an N-device mesh equals 1 device.

Runs 3 SGD steps of the real tiny network (dropout and crop off, so both runs see the same
inputs) on one device and on all devices of a ``("data",)`` mesh (batch sharded, state
replicated) and prints the loss differences and the parameter difference relative to the
3-step update. On a CPU, fake the devices (issue 9's CPU part):

  XLA_FLAGS=--xla_force_host_platform_device_count=8 JAX_PLATFORMS=cpu \\
      python benchmarks/sharded_step_equivalence.py [--batch_size=8] [--notes=WORKSPACE_NOTES.md]
"""

from __future__ import annotations

import datetime
import sys

import jax
import numpy as np
import optax
from absl import flags
from jax.sharding import Mesh

from robotics_transformer import cli, configs, models, specs
from robotics_transformer.sequence_agent import sequence_agent as sa
from robotics_transformer.train_lib import sharding

from records import publish


def make_batch(network, model_config, batch_size: int, seed: int = 0) -> dict:
  rng = np.random.default_rng(seed)
  t = model_config.time_sequence_length
  actions = {k: np.asarray(v) for k, v in models.dummy_actions(network, batch_size, t).items()}
  actions["world_vector"] = rng.uniform(-1, 1, (batch_size, t, 3)).astype(np.float32)
  obs_spec = specs.rt1_observation_spec(model_config.image_height, model_config.image_width)
  return {
      "observation": specs.random_values(obs_spec, (batch_size, t), rng),
      "action": actions,
      "pad_mask": np.ones((batch_size, t), bool),
      "loss_mask": np.ones((batch_size,), np.float32),
  }


def run(devices, agent, variables, batch, steps: int):
  mesh = Mesh(np.asarray(devices), (sharding.BATCH_AXIS,))
  rep, shard = sharding.replicated(mesh), sharding.batch_sharded(mesh)
  state = jax.device_put(agent.init_state(variables, jax.random.PRNGKey(1)), rep)
  step = jax.jit(agent.train_step, in_shardings=(rep, shard), out_shardings=(rep, rep))
  losses = []
  for _ in range(steps):
    state, metrics = step(state, jax.device_put(batch, shard))
    losses.append(sa.summarize(metrics)["loss"])
  return jax.device_get(state.params), np.asarray(losses)


def define_flags(fv: flags.FlagValues) -> None:
  flags.DEFINE_integer("batch_size", 8, "Windows per step (divisible by the device count).",
                       lower_bound=1, flag_values=fv)
  flags.DEFINE_integer("steps", 3, "SGD steps.", lower_bound=1, flag_values=fv)
  flags.DEFINE_string("out", None, "Write the record (markdown) to this file.",
                      flag_values=fv)
  flags.DEFINE_string("notes", None, "Append a dated record to this notes file.",
                      flag_values=fv)


def main(argv: list[str] | None = None) -> None:
  args = cli.parse_flags(define_flags, argv, __doc__)
  config = configs.get_config("tiny").model
  config.dropout_rate = 0.0
  network = models.build_network(config, crop_images=False)
  variables = models.init_variables(network, config, jax.random.PRNGKey(0))
  batch = make_batch(network, config, args.batch_size)
  agent = sa.SequenceAgent(network, optax.sgd(0.1), optax.constant_schedule(0.1))
  p1, l1 = run(jax.devices()[:1], agent, variables, batch, args.steps)
  pn, ln = run(jax.devices(), agent, variables, batch, args.steps)
  init = jax.tree_util.tree_leaves(variables["params"])
  a, b = jax.tree_util.tree_leaves(p1), jax.tree_util.tree_leaves(pn)
  diff = np.sqrt(sum(float(np.sum((x - y) ** 2)) for x, y in zip(a, b)))
  update = np.sqrt(sum(float(np.sum((x - x0) ** 2)) for x, x0 in zip(a, init)))
  n = jax.device_count()
  record = (
      f"\n### Sharded train step == 1 device ({datetime.date.today()}, {n} x "
      f"{jax.devices()[0].device_kind})\n\nCommand: `python {' '.join(sys.argv)}` (tiny RT-1, "
      f"batch {args.batch_size}, {args.steps} SGD steps)\n\n"
      f"| devices | losses |\n| ---: | --- |\n| 1 | {', '.join(f'{x:.9g}' for x in l1)} |\n"
      f"| {n} | {', '.join(f'{x:.9g}' for x in ln)} |\n\n"
      f"max loss difference {np.max(np.abs(l1 - ln)):.3g}; ||params_1 - params_{n}|| / "
      f"||3-step update|| = {diff / update:.3g}\n")
  publish(record, out=args.out, notes=args.notes)


if __name__ == "__main__":
  main()
