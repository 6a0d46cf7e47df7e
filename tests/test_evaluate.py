"""The evaluate CLI's flags and the order of its work with several steps, on faked loading and
evaluation (the run itself is covered by test_core / test_report)."""

import sys
import types

import ml_collections
import pytest

from robotics_transformer import evaluate


def test_parse_args():
  args = evaluate.parse_args(["--checkpoint=/x", "--suite=all", "--episodes=3",
                              "--image_size=32x40", "--agents=policy,expert", "--step=7",
                              "--num_worlds=2"])
  assert args.image_size == (32, 40) and args.agents == ["policy", "expert"] and args.step == [7]
  assert evaluate.parse_args(["--agents=random"]).step == [None]         # unset: latest
  assert evaluate.parse_args(["--agents=random", "--step=500,best,all"]).step == [500, "best",
                                                                                 "all"]
  assert args.num_worlds == 2 and args.seed == 0 and not args.verbose
  assert evaluate.parse_args(["--agents=random"]).checkpoint is None
  assert evaluate.parse_args(["--agents=random", "--suite=close_drawer"]).suite == "close_drawer"


@pytest.mark.parametrize("argv", [["--agents=random", "--image_size=32"],
                                  ["--agents=nope"], ["--agents=policy"],
                                  ["--agents=random", "--episodes=0"],
                                  ["--agents=random", "--step=x"],
                                  ["--agents=random", "--step=5,-1"],
                                  ["--agents=random", "--step=5,5"],
                                  ["--agents=random", "--suite=other"],
                                  ["--agents=random", "--num-worlds=2"],
                                  ["--agents=random", "extra"]])
def test_bad_arguments_exit(argv, capsys):
  with pytest.raises(SystemExit) as e:
    evaluate.parse_args(argv)
  assert e.value.code == 1
  assert "FATAL Flags parsing error" in capsys.readouterr().err


def test_help(capsys):
  with pytest.raises(SystemExit) as e:
    evaluate.parse_args(["--help"])
  assert e.value.code == 0
  out = capsys.readouterr().out
  assert "--long_horizon" in out and "--num_worlds" in out and "(default: '8')" in out


def test_mp4_refused_before_any_work(monkeypatch, capsys):
  monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)
  monkeypatch.setitem(sys.modules, "av", None)
  with pytest.raises(SystemExit):
    evaluate.main(["--agents=random", "--videos", "--video_format=mp4"])
  assert "imageio-ffmpeg" in capsys.readouterr().err
  assert evaluate.parse_args(["--agents=random", "--video_format=mp4"]).video_format == "mp4"


def _fake_evaluation(monkeypatch):
  """evaluate.main's pieces faked: it loads, builds and evaluates nothing real; returns the log
  of what it did (loads, env builds, evaluations)."""
  from robotics_transformer.evaluation import core, report
  from robotics_transformer.sequence_agent import sequence_policy
  log = []
  config = ml_collections.ConfigDict({"name": "tiny", "model": {}})

  def load_policy(path, step=None, dtype=None):
    log.append(("load", step))
    return types.SimpleNamespace(config=config, variables={"step": step},
                                 image_shape=(32, 40, 3))

  def evaluate_policy(agent, *args, **kwargs):
    log.append(("evaluate", agent.name, agent.params, agent.act))
    return agent.name

  monkeypatch.setattr(sequence_policy, "load_policy", load_policy)
  monkeypatch.setattr(core, "make_env", lambda *args: log.append(("env",)) or
                      types.SimpleNamespace(tasks=[]))
  monkeypatch.setattr(core, "evaluate_policy", evaluate_policy)
  monkeypatch.setattr(report, "text_report", lambda results: "\n".join(results))
  return log


def test_several_steps_are_rows_of_one_compiled_evaluation(monkeypatch, capsys):
  from robotics_transformer.sequence_agent import checkpointing
  log = _fake_evaluation(monkeypatch)
  monkeypatch.setattr(checkpointing, "resolve_steps",
                      lambda workdir, steps: log.append(("resolve", steps)) or [3, 5, 8])
  assert evaluate.main(["--checkpoint=/w", "--step=3,5,latest", "--agents=policy,random"]) == 0
  # Every step is resolved before the env is built; the first is loaded first (its image size
  # and config), the others when their turn comes.
  assert log[:3] == [("resolve", [3, 5, "latest"]), ("load", 3), ("env",)]
  evaluations = [e for e in log if e[0] == "evaluate"]
  assert [e[1] for e in evaluations] == ["RT-1 (tiny) step 3", "RT-1 (tiny) step 5",
                                         "RT-1 (tiny) step 8", "random policy"]
  assert [e[2] for e in evaluations[:3]] == [{"step": 3}, {"step": 5}, {"step": 8}]
  # One set of agent functions for the steps: evaluate_policy's compiled rollout is reused.
  assert evaluations[0][3] is evaluations[1][3] is evaluations[2][3]
  assert [e for e in log if e[0] == "load"] == [("load", 3), ("load", 5), ("load", 8)]
  assert "RT-1 (tiny) step 8" in capsys.readouterr().out


def test_one_step_keeps_the_plain_name_and_a_bad_step_stops_before_any_work(monkeypatch,
                                                                             tmp_path):
  log = _fake_evaluation(monkeypatch)
  assert evaluate.main(["--checkpoint=/w", "--step=best"]) == 0
  assert log[0] == ("load", "best") and log[2][1] == "RT-1 (tiny)"
  log.clear()
  # Several steps need a training workdir: a converted policy folder is refused up front.
  with pytest.raises(FileNotFoundError, match="not a training workdir"):
    evaluate.main([f"--checkpoint={tmp_path}", "--step=1,2"])
  assert log == []
