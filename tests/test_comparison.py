"""evaluation.comparison: a row's training config on a mixture, the policy checks, latency."""

import numpy as np
import pytest

from fake_policy import FakePolicy, TokenPolicy, WrongDecodePolicy
from robotics_transformer.data import config as data_config
from robotics_transformer.evaluation import comparison


def _datasets():
  return {"a": data_config.dataset_config("/data/a", weight=2.0),
          "b": data_config.dataset_config("/data/b", adapter="sim_kuka", weight=1.0)}


def test_training_config_uses_the_scale_and_the_mixture():
  scale = comparison.SCALES["cpu"]
  config = comparison.training_config("rt1", scale, _datasets(), seed=5,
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
  scale = comparison.SCALES["cpu"]
  config = comparison.training_config("bcz", scale, _datasets(), steps=7, batch_size=2,
                                      pretrained_efficientnet="/weights")
  assert config.train.num_train_steps == 7 and config.data.batch_size == 2
  assert config.train.log_every_steps == 1
  assert config.train.pretrained_efficientnet == ""   # BC-Z has no EfficientNet
  assert comparison.training_config(
      "rt1", scale, _datasets(), pretrained_efficientnet="/weights"
  ).train.pretrained_efficientnet == "/weights"
  with pytest.raises(ValueError, match="datasets: expected at least one"):
    comparison.training_config("rt1", scale, {})
  # Checkpoint cadence: every N steps (the loop also saves the last step), never past the end.
  assert comparison.training_config("rt1", scale, _datasets(), steps=7, checkpoint_every=3
                                    ).train.checkpoint_every_steps == 3
  assert comparison.training_config("rt1", scale, _datasets(), steps=7, checkpoint_every=50
                                    ).train.checkpoint_every_steps == 7
  with pytest.raises(ValueError, match="checkpoint_every: expected >= 0"):
    comparison.training_config("rt1", scale, _datasets(), checkpoint_every=-1)


def test_check_policy_runs_network():
  comparison.check_policy_runs_network(FakePolicy())
  with pytest.raises(RuntimeError, match="differs from its infer_step on 'world_vector'"):
    comparison.check_policy_runs_network(FakePolicy(network_offset=0.1))


def test_check_policy_runs_network_tolerates_only_near_tie_token_flips():
  # Logits 1e-4 apart around a tie: the tokens flip (0 vs 1), the check accepts it.
  comparison.check_policy_runs_network(TokenPolicy([2.0, 2.00005], [2.00005, 2.0]))
  with pytest.raises(RuntimeError, match=r"action_logits differ by up to 0.5"):
    comparison.check_policy_runs_network(TokenPolicy([2.0, 2.5], [2.5, 2.0]))
  # Logits that agree but a flipped token that is no tie (a different decoding rule).
  with pytest.raises(RuntimeError, match=r"token \(0, 0\) differs \(0 vs 1\) and is not a near-tie"):
    comparison.check_policy_runs_network(WrongDecodePolicy([1.0, 3.0], [1.0, 3.0]))


def test_compare_policy_to_network_reports_the_logit_gap_and_the_flips():
  # Logits [2.0, 2.5] vs [2.5, 2.0]: max |diff| 0.5 over the scale max(1, 2.5) = 0.2; one flip.
  found = comparison.compare_policy_to_network(TokenPolicy([2.0, 2.5], [2.5, 2.0]))
  assert found.mismatched and found.mismatched[0].startswith("'gripper'")
  assert found.logit_diff == pytest.approx(0.5 / 2.5)
  assert found.flipped_tokens == 1 and not found.ok
  tie = comparison.compare_policy_to_network(TokenPolicy([2.0, 2.00005], [2.00005, 2.0]))
  assert tie.ok and tie.flipped_tokens == 1 and tie.near_tie_failure is None
  assert tie.logit_diff == pytest.approx(5e-5 / 2.00005, rel=1e-2)
  same = comparison.compare_policy_to_network(FakePolicy())   # continuous, no logits
  assert same.ok and same.mismatched == () and same.logit_diff is None
  assert same.flipped_tokens == 0


def test_latency_runs_warmups_plus_iters_on_the_policy_shapes():
  policy = FakePolicy()
  assert comparison.latency_ms(policy, 4) >= 0.0
  assert len(policy.observations) == 3 + 4
  obs = policy.observations[0]
  assert obs["image"].shape == (1, 4, 5, 3) and obs["image"].dtype == np.uint8
  assert obs["natural_language_embedding"].shape == (1, 512)
  with pytest.raises(ValueError, match="iters: expected >= 1, got 0"):
    comparison.latency_ms(policy, 0)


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


def test_offline_metrics_weights_real_frames_of_non_final_windows(tmp_path):
  from types import SimpleNamespace

  from robotics_transformer.data import synthetic
  kwargs = dict(num_episodes=3, steps_per_episode=(3, 8), image_shape=(8, 10, 3), seed=4)
  folder = synthetic.write_synthetic_dataset(tmp_path, "toy", image_encoding="png", **kwargs)
  scale = comparison.Scale("tiny", 8, 10, "pick", demos=3, steps=1, batch_size=4, episodes=1,
                           num_worlds=1)
  datasets = {"toy": data_config.dataset_config(folder, eval_split="train")}
  config = comparison.training_config("rt1", scale, datasets)
  config.data.num_workers = 1
  config.data.mask_last_step = True   # the original's mask: windows ending on is_last weigh 0
  policy = SimpleNamespace(network=_SignNetwork(), variables={"params": {}, "batch_stats": {}})
  got = comparison.offline_metrics(policy, config, datasets)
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
    comparison.offline_metrics(policy, config, {})
