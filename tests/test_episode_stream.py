"""EpisodeStream: every window once per epoch, determinism, resume, hold-out, bad episodes, its
files closed by close()."""

import concurrent.futures
import dataclasses

import numpy as np
import pytest

from open_files import open_files_under, requires_proc_fd
from robotics_transformer.data import adapters, synthetic
from robotics_transformer.data.episode_stream import EpisodeStream, StreamState
from robotics_transformer.data.holdout import InstructionHoldOut
from robotics_transformer.data.sources import EpisodeSource

SHAPE = (8, 10, 3)
INSTRUCTIONS = ("pick coke can", "pick sponge", "open top drawer")
KWARGS = dict(num_episodes=9, steps_per_episode=(1, 6), image_shape=SHAPE,
              instructions=INSTRUCTIONS, seed=5)


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
  return synthetic.write_synthetic_dataset(tmp_path_factory.mktemp("tfds"), "toy",
                                           episodes_per_shard=4, **KWARGS)


@pytest.fixture(scope="module")
def lengths():
  return [len(e["reward"]) for e in synthetic.synthetic_episodes(**KWARGS)]


@pytest.fixture(scope="module")
def pool():
  with concurrent.futures.ThreadPoolExecutor(2) as executor:
    yield executor


def _stream(folder, pool, *, seed=0, shuffle=True, repeat=True, held_out=(), split="train",
            segment_episodes=4, invalid="raise"):
  return EpisodeStream(EpisodeSource(folder, split), adapters.FRACTAL_ADAPTER,
                       image_size=(4, 5), holdout=InstructionHoldOut(held_out), seed=seed,
                       stream_id=0, shuffle=shuffle, repeat=repeat,
                       segment_episodes=segment_episodes, pool=pool, invalid_episodes=invalid)


def _ids(stream, refs):
  info = stream.describe_refs(refs)
  return list(zip(info["episode"], info["step"]))


def test_one_epoch_yields_every_window_once(folder, pool, lengths):
  stream = _stream(folder, pool)
  refs = stream.take(sum(lengths))
  expected = {(e, t) for e, n in enumerate(lengths) for t in range(n)}
  assert sorted(_ids(stream, refs)) == sorted(expected)
  assert stream.state.epoch == 1 and stream.state.offset == 0
  next_epoch = stream.take(sum(lengths))
  assert sorted(_ids(stream, next_epoch)) == sorted(expected)
  assert _ids(stream, next_epoch) != _ids(stream, refs)  # reshuffled each epoch
  assert refs[0].episode.frames.shape[1:] == (4, 5, 3)  # resized once, before windowing
  stream.close()


@requires_proc_fd
def test_close_closes_the_source_files(tmp_path, pool, lengths):
  folder = synthetic.write_synthetic_dataset(tmp_path, "toy", episodes_per_shard=4, **KWARGS)
  stream = _stream(folder, pool)
  stream.take(sum(lengths))  # one epoch: every episode read, the next segment loading
  assert len(open_files_under(folder)) == 3  # 9 episodes, 4 per shard
  stream.close()
  assert open_files_under(folder) == []


def test_unshuffled_order_is_the_split_order(folder, pool, lengths):
  stream = _stream(folder, pool, shuffle=False, repeat=False)
  refs = stream.take(1000)
  assert _ids(stream, refs) == [(e, t) for e, n in enumerate(lengths) for t in range(n)]
  assert stream.exhausted and stream.take(5) == []
  stream.close()


def test_same_seed_same_order_other_seed_other_order(folder, pool):
  a, b, c = (_stream(folder, pool, seed=s) for s in (1, 1, 2))
  first = [_ids(a, a.take(30)), _ids(b, b.take(30)), _ids(c, c.take(30))]
  assert first[0] == first[1] != first[2]
  for s in (a, b, c):
    s.close()


def test_restore_continues_identically(folder, pool):
  stream = _stream(folder, pool, seed=3)
  stream.take(13)
  saved = stream.state
  expected = stream.take(40)
  resumed = _stream(folder, pool, seed=3)
  resumed.restore(StreamState(**dataclasses.asdict(saved)))
  got = resumed.take(40)
  assert _ids(resumed, got) == _ids(stream, expected)
  for x, y in zip(got, expected):
    np.testing.assert_array_equal(x.episode.frames, y.episode.frames)
  with pytest.raises(ValueError, match="out of range"):
    resumed.restore(StreamState(0, 99, 0))
  stream.close()
  resumed.close()


def test_held_out_instructions_never_appear(folder, pool, lengths):
  stream = _stream(folder, pool, held_out=["Pick Sponge"])
  refs = stream.take(3 * sum(lengths))
  instructions = set(stream.describe_refs(refs)["instruction"])
  assert instructions == {"pick coke can", "open top drawer"}
  episodes = {e for e, _ in _ids(stream, refs)}
  assert episodes == {e for e in range(9) if e % 3 != 1}
  assert stream.counts["held_out"] >= 3
  stream.close()


def test_everything_held_out_raises(folder, pool):
  stream = _stream(folder, pool, held_out=INSTRUCTIONS)
  with pytest.raises(adapters.EpisodeError, match="no windows left after filtering"):
    stream.take(1)
  stream.close()


@pytest.fixture(scope="module")
def bad_folder(tmp_path_factory):
  episodes = list(synthetic.synthetic_episodes(num_episodes=3, steps_per_episode=3,
                                               image_shape=SHAPE))
  episodes[1]["action"]["world_vector"][2, 1] = np.nan
  return synthetic.write_unvalidated_dataset(tmp_path_factory.mktemp("bad"), "bad", episodes,
                                             SHAPE)


def test_nan_action_names_dataset_episode_key_and_value(bad_folder, pool):
  stream = _stream(bad_folder, pool, shuffle=False)
  with pytest.raises(adapters.EpisodeError,
                     match=r"dataset 'bad' episode 1 of split 'train'.*"
                           r"'steps/action/world_vector'.*expected finite values.*nan.*step 2"):
    stream.take(100)
  stream.close()


def test_skip_invalid_episodes(bad_folder, pool):
  stream = _stream(bad_folder, pool, shuffle=False, repeat=False, invalid="skip")
  refs = stream.take(100)
  assert {e for e, _ in _ids(stream, refs)} == {0, 2}
  assert stream.counts["invalid"] == 1
  stream.close()
