"""benchmarks/policy_dispatch.py: its verdict per row follows the comparison (a policy that
decodes its own way fails and sets the exit status), errors are rows, bad flags are refused."""

import numpy as np
import pytest

from benchmark_loading import benchmark_module


@pytest.fixture(scope="module")
def pd():
  with benchmark_module("policy_dispatch") as module:
    yield module


class _Network:
  """One tokenized dimension with two bins: token = argmax(logits + shift)."""

  def __init__(self, logits, flip=False):
    self.logits, self.flip = np.asarray(logits, np.float32).reshape(1, 1, 2), flip

  def apply(self, variables, obs, state, method):
    assert method == "infer_step"
    token = self.logits.argmax(-1).astype(np.int32)
    if self.flip:
      token = 1 - token
    return ({"gripper": token.astype(np.float32)}, state,
            {"action_logits": self.logits, "action_tokens": token})


class _Policy:
  image_shape = (4, 5, 3)
  variables = {}

  def __init__(self, flip):
    self.network, self.own = _Network([1.0, 3.0]), _Network([1.0, 3.0], flip=flip)

  def initial_state(self, batch):
    return np.zeros(batch, np.int32)

  def step_with_info(self, state, obs):
    return self.own.apply(self.variables, obs, state, method="infer_step")

  def step(self, state, obs):
    actions, state, _ = self.step_with_info(state, obs)
    return actions, state


def test_a_policy_that_decodes_its_own_way_fails_the_row(pd, monkeypatch, tmp_path):
  monkeypatch.setattr(pd, "row_policy", lambda row, *a: _Policy(flip=(row == "bcz")))
  out = tmp_path / "dispatch.md"
  status = pd.main(["--rows=rt1,bcz", "--base=tiny", "--image=4x5", "--latency_iters=1",
                    f"--out={out}"])
  assert status == 1
  table = out.read_text()
  rt1_line = next(l for l in table.splitlines() if l.startswith("| rt1 |"))
  bcz_line = next(l for l in table.splitlines() if l.startswith("| bcz |"))
  assert "| none | 0.00e+00 | 0 | pass |" in rt1_line
  # Logits agree but the token flipped with a logit gap of 2 (no near-tie): a failure.
  assert "| 'gripper' | 0.00e+00 | 1 | FAIL: token (0, 0) differs (0 vs 1) and is not a near-tie" in bcz_line


def test_a_row_that_raises_is_reported_and_the_rest_run(pd, monkeypatch, tmp_path):
  def row_policy(row, *args):
    if row == "gato":
      raise MemoryError("RESOURCE_EXHAUSTED: out of memory\nmore lines")
    return _Policy(flip=False)
  monkeypatch.setattr(pd, "row_policy", row_policy)
  out = tmp_path / "dispatch.md"
  assert pd.main(["--rows=gato,rt1", "--latency_iters=1", f"--out={out}"]) == 1
  table = out.read_text()
  assert "| gato | - | - | - | - | ERROR: MemoryError: RESOURCE_EXHAUSTED: out of memory |" in table
  assert "| rt1 |" in table and "more lines" not in table


def test_bad_flags_are_refused(pd, capsys):
  with pytest.raises(SystemExit):
    pd.main(["--rows=rt1,resnet99"])
  assert "unknown ['resnet99']" in capsys.readouterr().err
  with pytest.raises(SystemExit):
    pd.main(["--image=256by320"])
  assert "expected HEIGHTxWIDTH" in capsys.readouterr().err
