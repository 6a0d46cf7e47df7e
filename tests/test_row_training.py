"""experiments.row_training: a row's training config on a mixture, its offline metrics."""

import numpy as np
import pytest

from robotics_transformer.data import config as data_config
from robotics_transformer.experiments import row_training


def _datasets():
  return {"a": data_config.dataset_config("/data/a", weight=2.0),
          "b": data_config.dataset_config("/data/b", adapter="sim_kuka", weight=1.0)}


def test_training_config_uses_the_scale_and_the_mixture():
  scale = row_training.SCALES["cpu"]
  config = row_training.training_config("rt1", scale, _datasets(), seed=5,
                                        held_out_instructions=["pick apple"])
  assert sorted(config.data.datasets) == ["a", "b"]
  assert config.data.datasets.b.adapter == "sim_kuka" and config.data.datasets.a.weight == 2.0
  assert config.data.held_out_instructions == ("pick apple",)
  assert (config.data.image_height, config.data.image_width) == (64, 80)
  assert (config.model.image_height, config.model.image_width) == (64, 80)
  assert config.data.batch_size == scale.batch_size
  assert config.train.num_train_steps == scale.steps
  assert config.train.seed == 5
  assert config.train.checkpoint_every_steps == scale.steps   # one checkpoint, at the end
  assert config.train.log_every_steps == max(1, scale.steps // 20)   # 20 log lines
  assert config.train.eval_every_steps == 0 and config.sim_eval.every_steps == 0
  assert not config.demo_data.enabled and not config.train.async_checkpointing
  assert config.train.pretrained_efficientnet == ""


def test_training_config_overrides_and_errors():
  scale = row_training.SCALES["cpu"]
  config = row_training.training_config("bcz", scale, _datasets(), steps=7, batch_size=2,
                                        pretrained_efficientnet="/weights")
  assert config.train.num_train_steps == 7 and config.data.batch_size == 2
  assert config.train.log_every_steps == 1
  assert config.train.pretrained_efficientnet == ""   # BC-Z has no EfficientNet
  assert row_training.training_config(
      "rt1", scale, _datasets(), pretrained_efficientnet="/weights"
  ).train.pretrained_efficientnet == "/weights"
  with pytest.raises(ValueError, match="datasets: expected at least one"):
    row_training.training_config("rt1", scale, {})
  # Checkpoint cadence: every N steps (the loop also saves the last step), never past the end.
  assert row_training.training_config("rt1", scale, _datasets(), steps=7, checkpoint_every=3
                                      ).train.checkpoint_every_steps == 3
  assert row_training.training_config("rt1", scale, _datasets(), steps=7, checkpoint_every=50
                                      ).train.checkpoint_every_steps == 7
  with pytest.raises(ValueError, match="checkpoint_every: expected >= 0"):
    row_training.training_config("rt1", scale, _datasets(), checkpoint_every=-1)


class _SignNetwork:
  """Labels all 0; predicts 0 exactly where the frame's world_vector x >= 0 (else 1)."""

  class action_tokenizer:  # what SequenceAgent reads of a network's tokenizer
    @staticmethod
    def token_slices():
      return {}

  def apply(self, variables, observations, actions, train):
    import jax.numpy as jnp
    assert not train
    x = actions["world_vector"][..., 0]                              # [B, T]
    labels = jnp.zeros(x.shape + (11,), jnp.int32)
    predicted = jnp.broadcast_to(jnp.where(x >= 0, 0, 1)[..., None], labels.shape)
    return {"action_labels": labels, "predicted_tokens": predicted,
            "action_loss": jnp.zeros(x.shape)}


def _toy_rt1_config(tmp_path, **kwargs):
  """(rt1 training config at the tiny scale, its datasets) on a synthetic dataset of
  ``synthetic.write_synthetic_dataset(**kwargs)`` evaluated on all of it, one worker."""
  from robotics_transformer.data import synthetic
  folder = synthetic.write_synthetic_dataset(tmp_path, "toy", image_encoding="png", **kwargs)
  height, width, _ = kwargs["image_shape"]
  scale = row_training.Scale("tiny", height, width, "pick", demos=kwargs["num_episodes"],
                             steps=1, batch_size=4, episodes=1, num_worlds=1)
  datasets = {"toy": data_config.dataset_config(folder, eval_split="train")}
  config = row_training.training_config("rt1", scale, datasets)
  config.data.num_workers = 1
  return config, datasets


def test_offline_metrics_weights_real_frames_of_non_final_windows(tmp_path):
  from types import SimpleNamespace

  from robotics_transformer.data import synthetic
  kwargs = dict(num_episodes=3, steps_per_episode=(3, 8), image_shape=(8, 10, 3), seed=4)
  config, datasets = _toy_rt1_config(tmp_path, **kwargs)
  config.data.mask_last_step = True   # the original's mask: windows ending on is_last weigh 0
  policy = SimpleNamespace(network=_SignNetwork(), variables={"params": {}, "batch_stats": {}})
  got = row_training.offline_metrics(policy, config, datasets)
  # Reference: windows of 6 frames end at every step but the last; frames before the episode
  # start are padding (weight 0); each real frame counts once per window that holds it.
  correct = total = 0
  for steps in synthetic.synthetic_episodes(**kwargs):
    x = steps["action"]["world_vector"][:, 0]
    for end in range(len(x) - 1):
      frames = x[max(0, end - 5):end + 1]
      correct += int(np.sum(frames >= 0))
      total += len(frames)
  assert got["accuracy"] == pytest.approx(correct / total, abs=1e-6)
  assert "cross_entropy" not in got                      # the fake network has no logits
  with pytest.raises(ValueError, match="datasets: expected at least one"):
    row_training.offline_metrics(policy, config, {})


@pytest.mark.parametrize("scale,worlds", [("cpu", 8), ("small", 512)])
def test_demos_are_collected_with_the_scales_settings(scale, worlds, monkeypatch):
  from robotics_transformer.sim import collect
  calls = []
  monkeypatch.setattr(collect, "collect_demos", lambda *a, **k: calls.append((a, k)))
  tasks = ["t1"]
  row_training.collect_scale_demos("/out/demos", tasks, 48, row_training.SCALES[scale],
                                   seed=2, name="x_demos")
  s = row_training.SCALES[scale]
  assert calls == [(("/out/demos", tasks, 48),
                    {"num_worlds": worlds, "height": s.height, "width": s.width, "seed": 2,
                     "labels": s.labels, "schedule": s.schedule, "progress": False,
                     "name": "x_demos"})]
  # The small scale: the GPU recipe's demos (expert's intended actions, skill-balanced).
  assert (s.labels, s.schedule) == (("intended", "skills") if scale == "small"
                                    else ("executed", "tasks"))


def test_offline_metrics_fed_back_equals_teacher_forced_for_rt1(tmp_path):
  # RT-1 zeroes its action tokens, so decoding the windows in closed loop from an empty state
  # must score what its training call scores at their last frames.
  from types import SimpleNamespace

  import baseline_testing
  from robotics_transformer import models
  config, datasets = _toy_rt1_config(tmp_path, num_episodes=2, steps_per_episode=(3, 5),
                                     image_shape=(32, 40, 3), seed=2)
  network = models.build_network(config.model)
  # Output biases favour bins 0-2, so some predictions hit the labels (terminate classes).
  variables = baseline_testing.random_variables(network, config.model, bias_low_bins=True)
  got = row_training.offline_metrics(SimpleNamespace(network=network, variables=variables),
                                     config, datasets, fed_back=True)
  assert set(got) >= {"accuracy", "last_frame/accuracy", "fed_back/accuracy"}
  assert got["fed_back/accuracy"] == pytest.approx(got["last_frame/accuracy"], abs=1e-6)
  assert 0 < got["last_frame/accuracy"] < 1
