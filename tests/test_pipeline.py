"""End-to-end pipeline on small RLDS sets written in the fractal schema."""

import concurrent.futures
import json
import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

from open_files import open_files_under, requires_proc_fd
from robotics_transformer import specs
from robotics_transformer.data import config as config_lib
from robotics_transformer.data import pipeline, sources, synthetic

SHAPE = (8, 10, 3)
INSTRUCTIONS = ("pick coke can", "pick sponge", "move apple near sponge")
KWARGS = dict(num_episodes=8, steps_per_episode=(2, 9), image_shape=SHAPE,
              instructions=INSTRUCTIONS, seed=11)


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
  return synthetic.write_synthetic_dataset(tmp_path_factory.mktemp("tfds"), "toy",
                                           episodes_per_shard=3, image_encoding="png", **KWARGS)


@pytest.fixture(scope="module")
def episodes():
  return list(synthetic.synthetic_episodes(**KWARGS))


def _config(folder, **changes):
  cfg = config_lib.get_config()
  cfg.datasets.fractal.dataset = folder
  cfg.datasets.fractal.train_split = "train"
  cfg.datasets.fractal.eval_split = "train[75%:]"
  cfg.batch_size = 4
  cfg.image_height, cfg.image_width = SHAPE[:2]
  cfg.segment_episodes = 3
  cfg.num_workers = 2
  for key, value in changes.items():
    cfg[key] = value
  return cfg


def _reference_window(episode, end, length=6):
  """Window ending at `end`, built directly from the written arrays (zero padding)."""
  steps = np.arange(end - length + 1, end + 1)
  real = steps >= 0
  image = np.zeros((length, *SHAPE), np.uint8)
  image[real] = episode["observation"]["image"][steps[real]]
  action = {}
  for key, value in episode["action"].items():
    out = np.zeros((length, value.shape[1]), value.dtype)
    out[real] = value[steps[real]]
    if key == "terminate_episode":
      out[~real] = [0, 1, 0]
    action[key] = out
  return image, action, real


@pytest.mark.parametrize("mask_last_step", [True, False])
def test_windows_align_with_the_episodes(folder, episodes, mask_last_step):
  cfg = _config(folder, mask_last_step=mask_last_step)
  with pipeline.make_train_iterator(cfg, with_info=True) as iterator:
    for _ in range(6):
      batch, info = next(iterator)
      assert isinstance(batch["observation"]["image"], jax.Array)
      for i, (episode_id, end) in enumerate(zip(info["episode"], info["step"])):
        episode = episodes[episode_id]
        image, action, real = _reference_window(episode, end)
        np.testing.assert_array_equal(np.asarray(batch["observation"]["image"][i]), image)
        np.testing.assert_array_equal(np.asarray(batch["pad_mask"][i]), real)
        for key in action:
          np.testing.assert_array_equal(np.asarray(batch["action"][key][i]), action[key])
        embedding = np.asarray(batch["observation"]["natural_language_embedding"][i])
        np.testing.assert_array_equal(embedding[-1],
                                      episode["observation"]["natural_language_embedding"][end])
        is_final = end == len(episode["reward"]) - 1
        assert float(batch["loss_mask"][i]) == (0.0 if is_final and mask_last_step else 1.0)
        assert info["instruction"][i] == episode["observation"]["natural_language_instruction"]


def test_held_out_instructions_never_reach_training_batches(folder):
  cfg = _config(folder, held_out_instructions=("pick sponge",))
  seen = set()
  with pipeline.make_train_iterator(cfg, with_info=True) as iterator:
    for _ in range(15):
      seen.update(next(iterator)[1]["instruction"].tolist())
  assert seen == {"pick coke can", "move apple near sponge"}


def _batches(cfg, count, state=None):
  with pipeline.make_train_iterator(cfg, state=state) as iterator:
    batches = [jax.tree_util.tree_map(np.asarray, next(iterator)) for _ in range(count)]
    return batches, iterator.state()


def _assert_same(xs, ys):
  for x, y in zip(xs, ys):
    jax.tree_util.tree_map(np.testing.assert_array_equal, x, y)


def test_batches_follow_the_batch_contract(folder):
  """Every batch is a specs.Batch of the configured size: [B, T] frames of the config's images
  and 512-d embeddings, the released actions, pad_mask [B, T], loss_mask [B]."""
  cfg = _config(folder)
  batches, _ = _batches(cfg, 2)
  for batch in batches:
    assert specs.check_batch(batch, specs.rt1_observation_spec(*SHAPE[:2]),
                             specs.rt1_action_spec()) == (4, 6)


def test_deterministic_given_the_seed(folder):
  cfg = _config(folder, crop_augmentation=True)
  first, _ = _batches(cfg, 3)
  again, _ = _batches(cfg, 3)
  _assert_same(first, again)
  one_worker, _ = _batches(_config(folder, crop_augmentation=True, num_workers=1,
                                   prefetch_batches=1), 3)
  _assert_same(first, one_worker)  # thread count and prefetch do not change the order
  other, _ = _batches(_config(folder, crop_augmentation=True, seed=1), 3)
  assert not np.array_equal(first[0]["observation"]["image"], other[0]["observation"]["image"])


def test_resume_from_state_gives_identical_batches(folder):
  cfg = _config(folder, crop_augmentation=True)
  uninterrupted, _ = _batches(cfg, 7)
  _, state = _batches(cfg, 3)
  state = json.loads(json.dumps(state))  # as a checkpoint stores it
  resumed, _ = _batches(cfg, 4, state=state)
  _assert_same(resumed, uninterrupted[3:])
  with pytest.raises(ValueError, match="different data config"):
    pipeline.make_train_iterator(_config(folder, seed=5), state=state)


@requires_proc_fd
def test_closed_iterators_leave_no_shard_file_open(tmp_path):
  # A folder of its own: the other tests' sources may still hold the shared one's files.
  folder = synthetic.write_synthetic_dataset(tmp_path, "toy", episodes_per_shard=3, **KWARGS)
  with pipeline.make_train_iterator(_config(folder)) as it:
    for _ in range(6):  # 4 windows per batch: every episode's segment read at least once
      next(it)
    assert open_files_under(folder)  # 3 shard files, opened by the reads
  with pipeline.make_eval_iterator(_config(folder)) as it:
    list(it)
  assert open_files_under(folder) == []


def test_eval_iterator_is_one_pass_without_augmentation(folder, episodes):
  cfg = _config(folder, crop_augmentation=True)
  eval_episodes = range(6, 8)  # train[75%:] of 8 episodes
  total = sum(len(episodes[e]["reward"]) for e in eval_episodes)
  with pipeline.make_eval_iterator(cfg, with_info=True) as iterator:
    batches = list(iterator)
  infos = [info for _, info in batches]
  real = np.concatenate([~i["is_padding"] for i in infos])
  assert real.sum() == total
  assert set(np.concatenate([i["episode"] for i in infos])) == set(eval_episodes)
  batch, info = batches[0]
  image, _, _ = _reference_window(episodes[info["episode"][0]], info["step"][0])
  np.testing.assert_array_equal(np.asarray(batch["observation"]["image"][0]), image)


def test_errors_reach_the_caller(folder, tmp_path):
  with pytest.raises(sources.DatasetNotFoundError, match="give the version explicitly"):
    cfg = _config(folder)
    cfg.datasets.fractal.dataset = "toy"
    cfg.data_dir = os.path.dirname(os.path.dirname(folder))
    pipeline.make_train_iterator(cfg)
  episode = synthetic.synthetic_episode(np.random.default_rng(0), 3, SHAPE)
  episode["action"]["rotation_delta"][1] = np.inf
  bad = synthetic.write_unvalidated_dataset(tmp_path, "bad", [episode], SHAPE)
  with pipeline.make_train_iterator(_config(bad)) as iterator:
    with pytest.raises(ValueError, match=r"dataset 'bad' episode 0.*rotation_delta.*inf"):
      next(iterator)
  with pytest.raises(ValueError, match="not divisible by the 2 data shards"):
    pipeline.build_batcher(_config(folder, batch_size=3), process_count=2, pool=None)


_SHARDED_SCRIPT = textwrap.dedent("""
    import sys
    import jax, numpy as np
    from jax.sharding import Mesh, PartitionSpec
    from robotics_transformer.data import config as config_lib, pipeline
    cfg = config_lib.get_config()
    cfg.datasets.fractal.dataset = sys.argv[1]
    cfg.datasets.fractal.train_split = "train"
    cfg.batch_size, cfg.image_height, cfg.image_width, cfg.num_workers = 8, 8, 10, 2
    assert len(jax.devices()) == 4, jax.devices()
    mesh = Mesh(np.array(jax.devices()).reshape(4, 1), ("data", "model"))
    with pipeline.make_train_iterator(cfg, mesh=mesh) as iterator:
      batch = next(iterator)
    image = batch["observation"]["image"]
    assert image.shape == (8, 6, 8, 10, 3), image.shape
    assert image.sharding.spec == PartitionSpec("data"), image.sharding
    assert sorted(s.data.shape[0] for s in image.addressable_shards) == [2, 2, 2, 2]
    assert batch["loss_mask"].sharding.spec == PartitionSpec("data")
    cfg.batch_size = 6
    try:
      pipeline.make_train_iterator(cfg, mesh=mesh)
      raise AssertionError("batch 6 over 4 devices was accepted")
    except ValueError as e:
      assert "not divisible by the 4 devices" in str(e), e
    print("SHARDED_OK")
""")


def test_global_arrays_sharded_over_four_devices(folder):
  env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4",
         "JAX_PLATFORMS": "cpu"}
  result = subprocess.run([sys.executable, "-c", _SHARDED_SCRIPT, folder], env=env,
                          capture_output=True, text=True, timeout=300)
  assert "SHARDED_OK" in result.stdout, result.stderr[-3000:]


def test_hosts_build_disjoint_halves_of_the_global_batch(folder, episodes):
  cfg = _config(folder, batch_size=8)
  total = sum(len(e["reward"]) for e in episodes)
  seen = []
  with concurrent.futures.ThreadPoolExecutor(2) as pool:
    for host in range(2):
      batcher = pipeline.build_batcher(cfg, process_index=host, process_count=2, pool=pool)
      batch, info = next(batcher)
      assert batch["observation"]["image"].shape[0] == 4  # half of the global batch
      host_episodes = set(info["episode"].tolist())
      assert all(e % 2 == host for e in host_episodes)
      seen.append(host_episodes)
      batcher.close()
  assert not seen[0] & seen[1] and total > 8


def test_process_shards_are_contiguous_blocks():
  assert pipeline.process_shards(0, 1, 2) == range(1, 2)  # 0: one shard per process
  assert pipeline.process_shards(4, 0, 2) == range(0, 2)
  assert pipeline.process_shards(4, 1, 2) == range(2, 4)
  assert pipeline.process_shards(2, 0, 1) == range(0, 2)
  with pytest.raises(ValueError, match="num_shards: expected 0 or a positive multiple of the 2 "
                                       "processes, got 3"):
    pipeline.process_shards(3, 0, 2)


def test_one_process_with_two_shards_yields_both_shards_batches(folder):
  """The global batch of one process with data.num_shards=2 is shard 0's windows then shard
  1's, each shard built as a host of a 2-process run builds its half."""
  cfg = _config(folder, batch_size=8, num_shards=2, crop_augmentation=True)
  with concurrent.futures.ThreadPoolExecutor(2) as pool:
    halves = [pipeline.build_batcher(cfg, process_index=k, process_count=2, pool=pool)
              for k in range(2)]
    expected = [[next(h) for h in halves] for _ in range(3)]
    for h in halves:
      h.close()
  with pipeline.make_train_iterator(cfg, with_info=True) as iterator:
    for (batch0, info0), (batch1, info1) in expected:
      batch, info = next(iterator)
      jax.tree_util.tree_map(
          lambda got, a, b: np.testing.assert_array_equal(np.asarray(got),
                                                          np.concatenate([a, b])),
          batch, batch0, batch1)
      assert info["episode"].tolist() == info0["episode"].tolist() + info1["episode"].tolist()
      assert all(e % 2 == 0 for e in info0["episode"]) and all(e % 2 for e in info1["episode"])


def test_shard_states_resume_and_refuse_other_layouts(folder):
  two = _config(folder, batch_size=8, num_shards=2)
  uninterrupted, _ = _batches(two, 5)
  _, state = _batches(two, 2)
  state = json.loads(json.dumps(state))
  assert state["num_shards"] == 2 and sorted(state["shards"]) == ["0", "1"]
  # Automatic num_shards (0) keeps the checkpoint's 2 shards: the same order continues.
  resumed, _ = _batches(_config(folder, batch_size=8), 3, state=state)
  _assert_same(resumed, uninterrupted[2:])
  with pytest.raises(ValueError, match="saved with 2 data shards, data.num_shards is 4"):
    pipeline.make_train_iterator(_config(folder, batch_size=8, num_shards=4), state=state)
  missing = {**state, "shards": {"0": state["shards"]["0"]}}
  with pytest.raises(ValueError, match=r"no data shard 1 \(shards: \['0'\]\)"):
    pipeline.make_train_iterator(two, state=missing)


def test_version_1_state_of_a_single_process_run_resumes(folder):
  """A checkpoint's pipeline state written before data shards existed: {"version": 1,
  "fingerprint", "batcher"} of the one process."""
  cfg = _config(folder)
  uninterrupted, _ = _batches(cfg, 5)
  _, state = _batches(cfg, 2)
  old = {"version": 1, "fingerprint": state["shards"]["0"]["fingerprint"],
         "batcher": state["shards"]["0"]["batcher"]}
  resumed, _ = _batches(cfg, 3, state=json.loads(json.dumps(old)))
  _assert_same(resumed, uninterrupted[2:])


def test_sharded_eval_needs_a_batch_count(folder):
  with pytest.raises(ValueError, match="data.eval_num_batches must be set with 2 data shards"):
    pipeline.make_eval_iterator(_config(folder, batch_size=8, num_shards=2))
  with pipeline.make_eval_iterator(_config(folder, batch_size=8, num_shards=2,
                                           eval_num_batches=2)) as iterator:
    assert len(list(iterator)) == 2
