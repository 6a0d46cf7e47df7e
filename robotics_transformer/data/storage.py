"""Where dataset files live: local paths, or remote URLs read through ``etils.epath``.

A path is remote when it starts with one of the URL prefixes that ``etils.epath`` serves from a
remote backend (:data:`REMOTE_PREFIXES`). epath reads them through ``tf.io.gfile`` when
TensorFlow is installed (unless ``EPATH_USE_TF=false``), else through fsspec (``gcsfs`` for
``gs://``, ``s3fs`` for ``s3://``, ``adlfs`` for ``az://``, ``huggingface_hub`` for ``hf://``,
each installed separately). Any other ``scheme://`` is refused (epath would take it for a local
relative path). Local paths are read with ``os`` calls exactly as before.

Positioned reads (:class:`RandomAccessFile`): a local file through ``os.pread`` on one
descriptor (no shared file position, so no lock); a remote one through seek + read on one
epath file object under a lock, one read call per record (docs/data_pipeline.md, "Remote
datasets", says what that costs).

Writers of one local folder take turns through :func:`exclusive` (an ``flock`` on a lock file).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import re
import sys
import threading
from collections.abc import Iterator

from etils import epath

REMOTE_PREFIXES = ("gs://", "s3://", "az://", "hf://")
_SCHEME_RE = re.compile(r"([a-zA-Z][a-zA-Z0-9+.-]*)://")


def is_remote(path: str | os.PathLike) -> bool:
  """True for a URL with one of :data:`REMOTE_PREFIXES`, False for a local path.

  Raises:
    ValueError: any other ``scheme://`` URL (naming the path and the supported prefixes).
  """
  path = os.fspath(path)
  if path.startswith(REMOTE_PREFIXES):
    return True
  match = _SCHEME_RE.match(path)
  if match:
    raise ValueError(f"{path}: URL scheme '{match.group(1)}://' is not supported; remote "
                     f"datasets are read through etils.epath from {list(REMOTE_PREFIXES)}, "
                     "local ones are given as plain paths")
  return False


def refuse_remote_write(path: str | os.PathLike, what: str) -> None:
  """Raises ValueError when ``path`` (the ``what`` being written) is remote: writing needs a
  local folder (atomic renames, resumable state files)."""
  if is_remote(path):
    raise ValueError(f"{what} {os.fspath(path)!r}: writing to remote storage is not supported; "
                     "write to a local folder, then copy it (e.g. gsutil -m cp -r)")


def absolute(path: str | os.PathLike) -> str:
  """``os.path.abspath`` of a local path; a remote URL without its trailing slashes."""
  path = os.fspath(path)
  return path.rstrip("/") if is_remote(path) else os.path.abspath(path)


def _epath(path: str) -> epath.Path:
  is_remote(path)  # refuses other URL schemes, which epath would take for local paths
  return epath.Path(path)


def is_file(path: str) -> bool:
  return _epath(path).is_file()


def is_dir(path: str) -> bool:
  return _epath(path).is_dir()


def listdir(path: str) -> list[str]:
  """Names of the entries of the folder ``path``."""
  return [child.name for child in _epath(path).iterdir()]


def read_text(path: str) -> str:
  return _epath(path).read_text()


class RandomAccessFile:
  """Thread-safe positioned reads of one local or remote file, opened on construction.

  Attributes:
    path: the file's path or URL.
    size: its size in bytes.
  """

  def __init__(self, path: str | os.PathLike):
    self.path = os.fspath(path)
    self._lock = threading.Lock()
    if is_remote(self.path):
      self._fd = None
      self._file = epath.Path(self.path).open("rb")
      self._file.seek(0, os.SEEK_END)
      self.size = self._file.tell()
    else:
      self._fd = os.open(self.path, os.O_RDONLY)
      self._file = None
      self.size = os.fstat(self._fd).st_size

  def pread(self, length: int, offset: int) -> bytes:
    """Up to ``length`` bytes from byte ``offset`` (fewer only at the end of the file)."""
    if self._fd is not None:
      return os.pread(self._fd, length, offset)
    with self._lock:  # seek + read share the file object's position
      self._file.seek(offset)
      return self._file.read(length)

  def close(self) -> None:
    if self._fd is not None:
      os.close(self._fd)
      self._fd = None
    elif self._file is not None:
      self._file.close()
      self._file = None


# Lock files this process holds through `exclusive`: a second holder in the same process would
# wait for itself (flock conflicts between two descriptors of one file), so it is refused.
_HELD: set[str] = set()
_HELD_GUARD = threading.Lock()


@contextlib.contextmanager
def exclusive(lock_path: str | os.PathLike, what: str) -> Iterator[None]:
  """Holds an exclusive ``flock`` on the local file ``lock_path`` (created if missing) for the
  ``with`` block, so that processes writing one folder take turns instead of interleaving.

  Another process's holder is waited for, with one line on stderr naming ``what`` and the
  file. A second ``exclusive`` of the same file in this process raises RuntimeError instead of
  waiting for itself. The lock dies with its process, so a crashed holder never blocks a rerun.
  """
  lock_path = os.path.abspath(os.fspath(lock_path))
  with _HELD_GUARD:
    if lock_path in _HELD:
      raise RuntimeError(f"{what}: this process already holds {lock_path}; close the first "
                         "writer of that folder before opening another")
    _HELD.add(lock_path)
  try:
    os.makedirs(os.path.dirname(lock_path), exist_ok=True)
    with open(lock_path, "a") as lock:
      try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
      except BlockingIOError:
        print(f"{what}: waiting for the other process that holds {lock_path}", file=sys.stderr,
              flush=True)
        fcntl.flock(lock, fcntl.LOCK_EX)
      try:
        yield
      finally:
        fcntl.flock(lock, fcntl.LOCK_UN)
  finally:
    with _HELD_GUARD:
      _HELD.discard(lock_path)
