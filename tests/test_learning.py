"""Can the training pipeline learn at all? The real tiny network, agent, optimiser and input
pipeline overfit one episode, judged in inference mode (moving BatchNorm statistics, no
dropout, no crop) on that episode's windows, the terminate label included.

The episode is scripted like an expert's: a square moves over a gradient (``data.synthetic``
frames) while ``world_vector`` goes through three phases (+x, then -y, then +z; 0 elsewhere),
and the last step terminates. Predicting the label marginal scores 0.6-0.7 on
``world_vector`` and 0.9 on ``terminate_episode``; the thresholds need the phase read off the
frames. A broken loss normalisation, optimiser, BatchNorm bookkeeping or loss mask stays near
the marginal (the original recipe, ``tiny,original``, does at this budget: docs/training.md).
"""

import numpy as np

from robotics_transformer.configs import training
from robotics_transformer.data import config as data_config
from robotics_transformer.data import rlds_writer
from robotics_transformer.data import synthetic
from robotics_transformer.train_lib import loop

STEPS = 250
EPISODE_STEPS = 10
IMAGE = (32, 40, 3)


def overfit_config(folder: str, recipe: str = "tiny"):
  config = training.get_config(recipe)
  config.demo_data.enabled = False
  config.model.image_height, config.model.image_width = IMAGE[:2]
  config.data.image_height, config.data.image_width = IMAGE[:2]
  config.data.datasets = {"episode": data_config.dataset_config(
      folder, train_split="train", eval_split="train")}
  config.data.batch_size = 8
  config.data.num_workers = 1
  config.data.segment_episodes = 1
  config.train.num_train_steps = STEPS
  config.train.log_every_steps = STEPS
  config.train.checkpoint_every_steps = STEPS
  config.train.eval_every_steps = STEPS
  config.train.eval_num_batches = 2
  config.train.async_checkpointing = False
  config.model.crop_images = False   # as the tiny default: shifts hide the square's position
  if recipe == "tiny":
    config.train.optimizer.learning_rate = 1e-3
    config.train.optimizer.warmup_steps = 10
  return config


PHASES = ((0, 4, 0, 0.5), (4, 7, 1, -0.5), (7, EPISODE_STEPS, 2, 0.5))  # (start, end, dim, v)


def write_phased_episode(data_dir) -> str:
  """The module docstring's episode as an RLDS dataset; returns its folder."""
  steps = synthetic.synthetic_episode(np.random.default_rng(3), EPISODE_STEPS, IMAGE)
  world = np.zeros((EPISODE_STEPS, 3), np.float32)
  for start, end, dim, value in PHASES:
    world[start:end, dim] = value
  for key, value in steps["action"].items():
    if key != "terminate_episode":
      steps["action"][key] = np.zeros_like(value)
  steps["action"]["world_vector"] = world
  with rlds_writer.FractalRLDSWriter(data_dir, "phased", image_shape=IMAGE) as writer:
    writer.add_episode(steps, key="0")
    return writer.dataset_dir


def test_tiny_overfits_one_episode_in_inference_mode(tmp_path):
  folder = write_phased_episode(tmp_path / "data")
  result = loop.train_and_evaluate(overfit_config(folder), str(tmp_path / "run"),
                                   evaluator=None, progress=False)
  metrics = result.eval_metrics
  print({k: round(v, 3) for k, v in metrics.items() if "step_" not in k})
  assert metrics["accuracy/world_vector"] >= 0.95
  # Every window's frames are supervised, the last step's "terminate" among them.
  assert metrics["accuracy/terminate_episode"] == 1.0
