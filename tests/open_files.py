"""This process's open files under a folder, read from the OS's table (``/proc/self/fd``)."""

import os

import pytest

requires_proc_fd = pytest.mark.skipif(not os.path.isdir("/proc/self/fd"),
                                      reason="needs Linux's /proc/self/fd")


def open_files_under(folder: str) -> list[str]:
  """Sorted paths of this process's open file descriptors that lie inside ``folder``."""
  root = os.path.realpath(folder) + os.sep
  paths = []
  for fd in os.listdir("/proc/self/fd"):
    try:
      target = os.readlink(os.path.join("/proc/self/fd", fd))
    except OSError:  # the listing's own descriptor, already closed
      continue
    if target.startswith(root):
      paths.append(target)
  return sorted(paths)
