"""FractalRLDSWriter: round trip through tfds.builder_from_directory, resume, validation.

The reference for the files is TFDS with TensorFlow: its ``encode_example`` (images through
``tf.image.encode_*``), ``ExampleSerializer`` and ``tf.io.TFRecordWriter``, i.e. what this writer
wrote before it stopped using TensorFlow; tests against it are skipped without TensorFlow.
"""

import os
import subprocess
import sys
import threading

import numpy as np
import pytest
import tensorflow_datasets as tfds
from tensorflow_datasets.core import example_serializer
from tensorflow_datasets.proto import tf_example_pb2

from robotics_transformer.data import fractal_schema, rlds_writer, sources, synthetic, tfrecord

SHAPE = (8, 10, 3)
NEEDS_TF = "the reference reader/writer (TFDS with TensorFlow) needs the 'tf' extra"


def _episode(num_steps, seed=0):
  return synthetic.synthetic_episode(np.random.default_rng(seed), num_steps, SHAPE)


def _read_all(dataset_dir):
  pytest.importorskip("tensorflow", reason=NEEDS_TF)
  builder = tfds.builder_from_directory(dataset_dir)
  return list(tfds.as_numpy(builder.as_dataset(split="train")))


def test_round_trip_tfrecord(tmp_path):
  episodes = [_episode(n, seed=n) for n in (1, 3, 5)]
  meta = {"aspects": {"success": True}, "attributes": {"env": 7, "env_name": "classroom"}}
  with rlds_writer.FractalRLDSWriter(tmp_path, "toy", image_shape=SHAPE, episodes_per_shard=2,
                                     image_encoding="png") as writer:
    for episode in episodes:
      writer.add_episode(episode, episode_metadata=meta)
  read = _read_all(writer.dataset_dir)
  builder = tfds.builder_from_directory(writer.dataset_dir)
  assert builder.info.splits["train"].shard_lengths == [2, 1]
  assert len(read) == 3
  for episode in episodes:
    num_steps = len(episode["reward"])
    (got,) = [e for e in read if len(list(e["steps"])) == num_steps]
    steps = list(got["steps"])
    np.testing.assert_array_equal(np.stack([s["observation"]["image"] for s in steps]),
                                  episode["observation"]["image"])  # png: lossless
    for key, value in episode["action"].items():
      np.testing.assert_array_equal(np.stack([s["action"][key] for s in steps]), value)
    assert [s["is_first"] for s in steps] == [t == 0 for t in range(num_steps)]
    assert [s["is_last"] for s in steps] == [t == num_steps - 1 for t in range(num_steps)]
    assert steps[0]["observation"]["natural_language_instruction"] == b"pick coke can"
    assert got["aspects"]["success"] and not got["aspects"]["feasible"]
    assert got["attributes"]["env"] == 7 and got["attributes"]["env_name"] == b"classroom"
    assert got["attributes"]["location"] == 0


def test_jpeg_images_are_close(tmp_path):
  episode = _episode(2)
  with rlds_writer.FractalRLDSWriter(tmp_path, "toy", image_shape=SHAPE) as writer:
    writer.add_episode(episode)
  (got,) = _read_all(writer.dataset_dir)
  image = np.stack([s["observation"]["image"] for s in got["steps"]]).astype(np.float32)
  assert np.abs(image - episode["observation"]["image"]).mean() < 8.0


def _tf_reference_shard(path, episodes, metadata, image_shape, image_encoding):
  """Writes ``episodes`` as one TFRecord shard the TensorFlow way (the former writer)."""
  tf = pytest.importorskip("tensorflow", reason=NEEDS_TF)
  features = fractal_schema.fractal_features(image_shape, image_encoding)
  serializer = example_serializer.ExampleSerializer(features.get_serialized_info())
  with tf.io.TFRecordWriter(os.fspath(path)) as file_writer:
    for steps in episodes:
      example = {"steps": rlds_writer.validate_episode_steps(steps, image_shape),
                 **rlds_writer.validate_episode_metadata(metadata)}
      file_writer.write(serializer.serialize_example(features.encode_example(example)))


@pytest.mark.parametrize("image_shape, image_encoding", [
    ((64, 80, 3), "jpeg"), ((37, 53, 3), "jpeg"), ((256, 320, 3), "jpeg"),
    ((64, 80, 3), "png"), ((37, 53, 3), "png")])
def test_shards_are_byte_identical_to_tensorflows(tmp_path, image_shape, image_encoding):
  episodes = [synthetic.synthetic_episode(np.random.default_rng(n), n, image_shape)
              for n in (1, 4, 2)]
  meta = {"aspects": {"success": True}, "attributes": {"env": 3, "env_name": "kitchen"}}
  with rlds_writer.FractalRLDSWriter(tmp_path / "new", "toy", image_shape=image_shape,
                                     episodes_per_shard=3,
                                     image_encoding=image_encoding) as writer:
    for episode in episodes:
      writer.add_episode(episode, episode_metadata=meta)
  reference = tmp_path / "reference.tfrecord"
  _tf_reference_shard(reference, episodes, meta, image_shape, image_encoding)
  written = os.path.join(writer.dataset_dir, "toy-train.tfrecord-00000")
  with open(written, "rb") as f:
    got = f.read()
  expected = reference.read_bytes()
  assert len(got) == len(expected)
  # TFDS's serialize_example writes the Example's feature map in the protobuf runtime's hash
  # order, which changes between processes; ours is the deterministic (key-sorted) order.
  canonical = b"".join(
      tfrecord.frame_record(tf_example_pb2.Example.FromString(r).SerializeToString(
          deterministic=True)) for r in tfrecord.read_tfrecord(reference))
  assert got == canonical


def test_array_record_round_trip(tmp_path):
  episode = _episode(4)
  with rlds_writer.FractalRLDSWriter(tmp_path, "toy", image_shape=SHAPE,
                                     file_format="array_record") as writer:
    writer.add_episode(episode)
  source = tfds.builder_from_directory(writer.dataset_dir).as_data_source()["train"]
  assert len(source) == 1
  np.testing.assert_array_equal(source[0]["steps"][3]["action"]["world_vector"],
                                episode["action"]["world_vector"][3])


# A child process opens a writer of the folder argv[1]; with argv[2] "crash" it adds five
# episodes and dies without closing, with "wait" it waits for a line on stdin, then adds the
# episode "child" and closes.
_CHILD = """
import os, sys
import numpy as np
from robotics_transformer.data import rlds_writer, synthetic
shape = (8, 10, 3)
writer = rlds_writer.FractalRLDSWriter(sys.argv[1], "toy", image_shape=shape,
                                       episodes_per_shard=2)
print("opened", flush=True)
if sys.argv[2] == "crash":
  for i in range(5):
    writer.add_episode(synthetic.synthetic_episode(np.random.default_rng(i), 2, shape),
                       key=f"ep{i}")
  os._exit(1)  # killed: no close, the fifth episode only buffered
sys.stdin.readline()
writer.add_episode(synthetic.synthetic_episode(np.random.default_rng(0), 2, shape), key="child")
writer.close()
"""


def _child(tmp_path, mode):
  return subprocess.Popen([sys.executable, "-c", _CHILD, str(tmp_path), mode],
                          stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)


def test_crash_keeps_finished_shards_and_resume_skips_them(tmp_path):
  child = _child(tmp_path, "crash")
  assert child.wait(timeout=120) == 1
  dataset_dir = rlds_writer.dataset_folder(tmp_path, "toy", "1.0.0")
  # A half-written shard of the crash, as a kill during a write leaves it.
  for leftover in ("toy-train.tfrecord-00002", "toy-train.tfrecord-00002.tmp"):
    with open(os.path.join(dataset_dir, leftover), "wb") as f:
      f.write(b"half a shard")
  assert len(sources.EpisodeSource(dataset_dir)) == 4  # finished shards only
  resumed = rlds_writer.FractalRLDSWriter(tmp_path, "toy", image_shape=SHAPE,
                                          episodes_per_shard=2)
  assert resumed.completed_keys == {"ep0", "ep1", "ep2", "ep3"}
  assert resumed.num_episodes == 4
  assert not any(f.startswith("toy-train.tfrecord-00002") for f in os.listdir(
      resumed.dataset_dir))
  with pytest.raises(ValueError, match="ep1"):
    resumed.add_episode(_episode(2), key="ep1")
  for i in range(4, 7):
    resumed.add_episode(_episode(2, seed=i), key=f"ep{i}")
  resumed.close()
  assert len(sources.EpisodeSource(resumed.dataset_dir)) == 7


def test_a_writer_of_another_process_is_waited_for_then_resumed(tmp_path, capsys):
  child = _child(tmp_path, "wait")
  try:
    assert child.stdout.readline().strip() == "opened"
    opened = {}
    thread = threading.Thread(target=lambda: opened.setdefault(
        "writer", rlds_writer.FractalRLDSWriter(tmp_path, "toy", image_shape=SHAPE,
                                                episodes_per_shard=2)))
    thread.start()
    thread.join(timeout=1.0)
    assert thread.is_alive()  # waiting for the child's writer
    child.stdin.write("go\n")
    child.stdin.flush()
    assert child.wait(timeout=120) == 0
    thread.join(timeout=60)
  finally:
    child.kill()
  # Opened only after the child had written and closed: it resumes the child's episode.
  assert opened["writer"].completed_keys == {"child"}
  opened["writer"].close()
  assert "waiting for the other process that holds" in capsys.readouterr().err


def test_a_second_writer_in_one_process_is_refused_until_the_first_closes(tmp_path):
  first = rlds_writer.FractalRLDSWriter(tmp_path, "toy", image_shape=SHAPE)
  with pytest.raises(RuntimeError, match="already holds .*rlds_writer.lock"):
    rlds_writer.FractalRLDSWriter(tmp_path, "toy", image_shape=SHAPE)
  first.add_episode(_episode(1), key="a")
  first.close()
  with rlds_writer.FractalRLDSWriter(tmp_path, "toy", image_shape=SHAPE) as second:
    assert second.completed_keys == {"a"}


def test_resume_with_other_config_is_refused(tmp_path):
  with rlds_writer.FractalRLDSWriter(tmp_path, "toy", image_shape=SHAPE) as writer:
    writer.add_episode(_episode(1))
  with pytest.raises(ValueError, match="image_shape"):
    rlds_writer.FractalRLDSWriter(tmp_path, "toy", image_shape=(8, 12, 3))
  # The refused writer let go of the folder.
  rlds_writer.FractalRLDSWriter(tmp_path, "toy", image_shape=SHAPE).close()


def _steps_with(path, value, num_steps=3):
  steps = _episode(num_steps)
  node = steps
  for key in path[:-1]:
    node = node[key]
  if value is KeyError:
    del node[path[-1]]
  else:
    node[path[-1]] = value
  return steps


@pytest.mark.parametrize("path, value, error, message", [
    (("observation", "vector_to_go"), KeyError, KeyError, r"steps/observation.*vector_to_go"),
    (("action", "world_vector"), np.zeros((3, 2), np.float32), ValueError,
     r"steps/action/world_vector: expected shape \(3, 3\), got \(3, 2\)"),
    (("action", "rotation_delta"), np.full((3, 3), np.nan, np.float32), ValueError,
     r"rotation_delta: contains NaN"),
    (("observation", "image"), np.zeros((3, *SHAPE), np.float32), ValueError,
     r"image: expected dtype uint8, got float32"),
    (("action", "terminate_episode"), np.ones((3, 3), np.int32), ValueError, r"one-hot"),
    (("is_terminal",), np.array([True, False, False]), ValueError, r"is_terminal"),
    (("is_first",), np.array([False, True, False]), ValueError, r"is_first"),
    (("action", "spin"), np.zeros((3, 1), np.float32), KeyError, r"unknown keys \['spin'\]"),
])
def test_bad_steps_raise_clear_errors(tmp_path, path, value, error, message):
  writer = rlds_writer.FractalRLDSWriter(tmp_path, "toy", image_shape=SHAPE)
  with pytest.raises(error, match=message):
    writer.add_episode(_steps_with(path, value), key="bad")


def test_empty_episode_and_bad_metadata_raise(tmp_path):
  writer = rlds_writer.FractalRLDSWriter(tmp_path, "toy", image_shape=SHAPE)
  steps = _episode(1)
  steps["reward"] = np.zeros((0,), np.float32)
  with pytest.raises(ValueError, match="empty"):
    writer.add_episode(steps)
  with pytest.raises(KeyError, match="color"):
    writer.add_episode(_episode(1), episode_metadata={"aspects": {"color": True}})
  with pytest.raises(TypeError, match="attributes/env: expected an int"):
    writer.add_episode(_episode(1), episode_metadata={"attributes": {"env": "x"}})


def test_bad_constructor_arguments(tmp_path):
  with pytest.raises(ValueError, match="name"):
    rlds_writer.FractalRLDSWriter(tmp_path, "Bad-Name")
  with pytest.raises(ValueError, match="file_format"):
    rlds_writer.FractalRLDSWriter(tmp_path, "toy", file_format="parquet")
  with pytest.raises(ValueError, match="episodes_per_shard"):
    rlds_writer.FractalRLDSWriter(tmp_path, "toy", episodes_per_shard=0)
