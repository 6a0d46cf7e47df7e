"""PNG encoding of uint8 RGB images with the bytes of ``tf.image.encode_png`` (no TensorFlow).

``tf.image.encode_png`` (compression -1) is libpng 1.6 with its defaults; this reproduces them
(libpng's ``pngwutil.c``, PNG spec https://www.w3.org/TR/png/):

* chunks: signature, ``IHDR`` (8-bit RGB, no interlace), the zlib stream split into ``IDAT``
  chunks of 8192 bytes (libpng's buffer size; the last one shorter), ``IEND``; nothing else.
* row filters chosen per row, adaptively: each allowed filter (None, Sub, Up, Average, Paeth; a
  1-row image allows only None and Sub, a 1-column image only None and Up) filters the raw row,
  and the one with the smallest sum of ``min(b, 256 - b)`` over the filtered bytes wins, the
  earlier in that order on ties.
* zlib: level 6, strategy ``Z_FILTERED`` (``Z_DEFAULT_STRATEGY`` for a 1 x 1 image, which is
  never filtered), memory level 9 (the value whose output equals TensorFlow's, found by
  comparison), and for streams of at most 16384 bytes the smallest window with room for the
  data plus 262 bytes; the header's window field is then lowered to the smallest window that
  holds the data (libpng's ``optimize_cmf``).

The deflate bytes are zlib's (Python's ``zlib``); another zlib build (e.g. zlib-ng) may compress
differently. The image is lossless either way; ``tests/test_image_ops.py`` compares with TF.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_IDAT_BYTES = 8192
_SMALL_STREAM = 16384


def filter_rows(image: np.ndarray) -> bytes:
  """The filtered scanlines of uint8 [H, W, C]: per row, its filter type byte then its bytes."""
  height, width, channels = image.shape
  raw = image.reshape(height, width * channels).astype(np.int16)
  up = np.vstack([np.zeros((1, raw.shape[1]), np.int16), raw[:-1]])
  left = np.hstack([np.zeros((height, channels), np.int16), raw[:, :-channels]])
  up_left = np.hstack([np.zeros((height, channels), np.int16), up[:, :-channels]])
  estimate = left + up - up_left
  to_left, to_up = np.abs(estimate - left), np.abs(estimate - up)
  to_up_left = np.abs(estimate - up_left)
  paeth = np.where((to_left <= to_up) & (to_left <= to_up_left), left,
                   np.where(to_up <= to_up_left, up, up_left))
  filtered = np.stack([raw, raw - left, raw - up, raw - (left + up) // 2, raw - paeth]) & 0xFF
  allowed = np.ones(5, bool)
  if height == 1:
    allowed[[2, 3, 4]] = False
  if width == 1:
    allowed[[1, 3, 4]] = False
  cost = np.where(filtered < 128, filtered, 256 - filtered).sum(axis=2, dtype=np.int64)
  cost[~allowed] = np.iinfo(np.int64).max
  choice = np.argmin(cost, axis=0)  # the first of equal minima
  rows = filtered[choice, np.arange(height)].astype(np.uint8)
  return np.hstack([choice[:, None].astype(np.uint8), rows]).tobytes()


def _window_bits(data_size: int) -> int:
  bits = 15
  if data_size <= _SMALL_STREAM:
    half = 1 << (bits - 1)
    while data_size + 262 <= half:
      half >>= 1
      bits -= 1
  return max(bits, 9)  # zlib's deflate has no 256-byte window


def _optimize_cmf(stream: bytearray, data_size: int) -> None:
  """Lowers the zlib header's window size to the smallest that holds ``data_size`` bytes."""
  cmf = stream[0]
  if data_size > _SMALL_STREAM or (cmf & 0x0F) != 8 or (cmf & 0xF0) > 0x70:
    return
  info = cmf >> 4
  half = 1 << (info + 7)
  if data_size > half:
    return
  while True:
    half >>= 1
    info -= 1
    if not (info > 0 and data_size <= half):
      break
  cmf = (cmf & 0x0F) | (info << 4)
  flags = stream[1] & 0xE0
  flags += 0x1F - ((cmf << 8) + flags) % 0x1F
  stream[0], stream[1] = cmf, flags


def _chunk(kind: bytes, data: bytes) -> bytes:
  return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def encode_png(image: np.ndarray) -> bytes:
  """uint8 [H, W, 3] -> the PNG bytes ``tf.image.encode_png(image)`` gives (see module doc)."""
  image = np.asarray(image)
  if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3 or 0 in image.shape:
    raise ValueError(f"encode_png: expected uint8 [H, W, 3] with H, W >= 1, got {image.dtype} "
                     f"{image.shape}")
  height, width, _ = image.shape
  data = filter_rows(image)
  strategy = zlib.Z_FILTERED if (height, width) != (1, 1) else zlib.Z_DEFAULT_STRATEGY
  compressor = zlib.compressobj(6, zlib.DEFLATED, _window_bits(len(data)), 9, strategy)
  stream = bytearray(compressor.compress(data) + compressor.flush())
  _optimize_cmf(stream, len(data))
  stream = bytes(stream)
  header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
  idat = b"".join(_chunk(b"IDAT", stream[i:i + _IDAT_BYTES])
                  for i in range(0, len(stream), _IDAT_BYTES))
  return _SIGNATURE + _chunk(b"IHDR", header) + idat + _chunk(b"IEND", b"")
