"""TFRecord framing without TensorFlow, against the format spec and against TensorFlow's own files.

References: CRC-32C's RFC 3720 (B.4) check values and a bit-by-bit CRC written from the
polynomial; the framing against ``tf.io.TFRecordWriter`` output and ``tf.data.TFRecordDataset``
reading (skipped without TensorFlow).
"""

import os
import struct

import numpy as np
import pytest

from robotics_transformer.data import sources, synthetic, tfrecord

NEEDS_TF = "the reference TFRecord writer/reader is TensorFlow's ('tf' extra)"
RECORDS = [b"", b"x", b"hello tfrecord", bytes(range(256)) * 40]


def _bitwise_crc32c(data: bytes) -> int:
  """CRC-32C bit by bit: reflected polynomial 0x82F63B78, init and final XOR 0xFFFFFFFF."""
  crc = 0xFFFFFFFF
  for byte in data:
    crc ^= byte
    for _ in range(8):
      crc = (crc >> 1) ^ (0x82F63B78 if crc & 1 else 0)
  return crc ^ 0xFFFFFFFF


@pytest.mark.parametrize("data, expected", [
    (b"123456789", 0xE3069283),
    (bytes(32), 0x8A9136AA),  # RFC 3720 B.4
    (b"\xff" * 32, 0x62A8AB43),
    (bytes(range(32)), 0x46DD794E),
    (bytes(range(31, -1, -1)), 0x113FDB5C),
])
def test_crc32c_check_values(data, expected):
  assert tfrecord.crc32c(data) == expected
  assert _bitwise_crc32c(data) == expected


def test_crc32c_matches_bitwise_reference_on_random_data():
  data = np.random.default_rng(0).integers(0, 256, 3001, dtype=np.uint8).tobytes()
  assert tfrecord.crc32c(data) == _bitwise_crc32c(data)


def test_mask_is_rotate_right_15_plus_delta():
  for crc in (0, 1, 0xFFFFFFFF, 0x12345678, 0xE3069283):
    rotated = ((crc >> 15) | (crc << 17)) % 2**32
    assert tfrecord.mask_crc(crc) == (rotated + 0xA282EAD8) % 2**32


def test_frame_layout():
  framed = tfrecord.frame_record(b"abc")
  assert len(framed) == 12 + 3 + 4
  assert struct.unpack("<Q", framed[:8]) == (3,)
  assert struct.unpack("<I", framed[8:12]) == (tfrecord.masked_crc32c(framed[:8]),)
  assert framed[12:15] == b"abc"
  assert struct.unpack("<I", framed[15:]) == (tfrecord.masked_crc32c(b"abc"),)


def test_files_equal_tensorflows_and_read_both_ways(tmp_path):
  tf = pytest.importorskip("tensorflow", reason=NEEDS_TF)
  ours, theirs = tmp_path / "ours.tfrecord", tmp_path / "theirs.tfrecord"
  size = tfrecord.write_tfrecord(ours, RECORDS)
  with tf.io.TFRecordWriter(os.fspath(theirs)) as writer:
    for record in RECORDS:
      writer.write(record)
  assert ours.read_bytes() == theirs.read_bytes()
  assert size == os.path.getsize(ours)
  assert tfrecord.read_tfrecord(theirs) == RECORDS
  read = [r.numpy() for r in tf.data.TFRecordDataset(os.fspath(ours)).map(lambda x: x)]
  assert read == RECORDS


def test_round_trip_without_tensorflow(tmp_path):
  path = tmp_path / "f.tfrecord"
  tfrecord.write_tfrecord(path, RECORDS)
  assert tfrecord.read_tfrecord(path) == RECORDS


def _flip(path, position):
  with open(path, "r+b") as f:
    f.seek(position)
    byte = f.read(1)
    f.seek(position)
    f.write(bytes([byte[0] ^ 0x01]))


def test_corrupt_and_truncated_files_name_file_place_and_crcs(tmp_path):
  path = tmp_path / "f.tfrecord"
  tfrecord.write_tfrecord(path, RECORDS)
  second = 12 + len(RECORDS[0]) + 4  # byte offset of record 1
  _flip(path, second + 12)  # the data byte of record 1
  with pytest.raises(IOError, match=rf"f.tfrecord: corrupt record 1 at byte {second}: data CRC "
                     r"expected 0x[0-9a-f]{8}, got 0x[0-9a-f]{8}"):
    tfrecord.read_tfrecord(path)
  _flip(path, second + 12)
  _flip(path, second + 2)  # its length
  with pytest.raises(IOError, match=rf"corrupt TFRecord header at byte {second}: length CRC"):
    tfrecord.read_tfrecord(path)
  _flip(path, second + 2)
  with open(path, "r+b") as f:
    f.truncate(os.path.getsize(path) - 1)
  with pytest.raises(IOError, match=r"truncated record 3"):
    tfrecord.read_tfrecord(path)


def test_episode_source_checks_record_crcs(tmp_path):
  folder = synthetic.write_synthetic_dataset(tmp_path, "toy", num_episodes=2, steps_per_episode=2,
                                             image_shape=(8, 10, 3), episodes_per_shard=2)
  shard = os.path.join(folder, "toy-train.tfrecord-00000")
  source = sources.EpisodeSource(folder)
  source.read(0)
  _flip(shard, 12 + 100)  # inside record 0's data
  source = sources.EpisodeSource(folder)
  source.read(1)
  with pytest.raises(IOError, match=r"toy-train.tfrecord-00000: corrupt record 0 at byte 0"):
    source.read(0)
