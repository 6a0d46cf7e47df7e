"""experiments/heterogeneous_data.py and its script benchmarks/heterogeneous_data.py: domains,
mixtures, their collection at a scale, the evaluation plan, the rows, Table 4, the flags."""

import math
import types

import pytest

from benchmark_loading import benchmark_module
from episode_records import episode_records
from robotics_transformer.evaluation import core as evaluation
from robotics_transformer.experiments import heterogeneous_data as hd
from robotics_transformer.experiments import row_training
from robotics_transformer.sim import collect
from robotics_transformer.sim.backgrounds import Background
from robotics_transformer.sim.tasks import Skill


@pytest.fixture(scope="module")
def script():
  """The benchmark script, loaded from its file (benchmarks/ is not a package)."""
  with benchmark_module("heterogeneous_data") as module:
    yield module


def test_domains_differ_in_tasks_visuals_and_action_convention():
  a, b = hd.DOMAINS["a"].tasks(), hd.DOMAINS["b"].tasks()
  assert len(a) == len(b) == 6
  assert all(t.skill is Skill.PICK for t in a + b)
  assert {t.background for t in a} == {Background.ORIGINAL}
  assert {t.background for t in b} == {Background.NEW_KITCHEN}
  assert not {t.object for t in a} & {t.object for t in b}
  assert all(t.distractors == (0, 4) for t in a + b)        # the training randomisation
  assert (hd.DOMAINS["a"].action_convention, hd.DOMAINS["a"].adapter) == ("rt1", "fractal")
  assert (hd.DOMAINS["b"].action_convention, hd.DOMAINS["b"].adapter) == ("kuka", "sim_kuka")
  hd.check_disjoint(hd.DOMAINS)
  clash = {"a": hd.DOMAINS["a"], "c": hd.DOMAINS["a"]}
  with pytest.raises(ValueError, match="'pick coke can' is in domains a and a"):
    hd.check_disjoint(clash)


def test_unknown_object_is_refused():
  import dataclasses
  bad = dataclasses.replace(hd.DOMAINS["b"], objects=("paper bowl",))
  with pytest.raises(ValueError, match=r"objects \['paper bowl'\] have no seen pick task"):
    bad.tasks()


def test_mixtures():
  dirs = {"a": "/demos/a", "b": "/demos/b"}
  only_a, both = (hd.mixture(m, dirs) for m in hd.MODELS)
  assert list(only_a) == ["classroom"] and only_a["classroom"].dataset == "/demos/a"
  assert both["kitchen_kuka"].adapter == "sim_kuka" and both["classroom"].adapter == "fractal"
  weights = {k: v.weight for k, v in both.items()}
  share = weights["classroom"] / sum(weights.values())
  assert round(100 * share) == 67 and math.isclose(share, 2 / 3)   # 66/34 as the paper's 2 : 1
  with pytest.raises(KeyError, match=r"no demos for domains \['b'\]"):
    hd.mixture(hd.MODELS[1], {"a": "/demos/a"})


def test_eval_plan_has_each_domain_in_its_visuals():
  plan = hd.eval_plan()
  assert sorted(plan) == ["domain_a", "domain_b"]
  assert plan["domain_a"]["all"] == hd.DOMAINS["a"].tasks()
  assert {t.background for t in plan["domain_b"]["all"]} == {Background.NEW_KITCHEN}


def _records(suite, successes, episodes):
  return episode_records(suite, [i < successes for i in range(episodes)])


def _wilson_cell(k, n, z=1.959963984540054):
  p = k / n
  centre = (p + z * z / (2 * n)) / (1 + z * z / n)
  half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
  return f"{100 * p:.0f} [{100 * (centre - half):.0f}, {100 * (centre + half):.0f}] (n={n})"


def test_markdown_is_table_4():
  rows = []
  for model, (ka, kb) in zip(hd.MODELS, [(2, 0), (1, 3)]):
    results = evaluation.summarize(model.name, _records("domain_a", ka, 8)
                                   + _records("domain_b", kb, 8), 35)
    offline = {"a": {"accuracy": 0.5, "cross_entropy": 2.0},
               "b": {"accuracy": 0.25 + 0.5 * len(model.domains) / 4}}
    rows.append({"row": model.name, "data": model.data, "base": "tiny", "results": results,
                 "held_out": offline})
  text = hd.markdown(rows, "#### header")
  lines = text.splitlines()
  assert lines[0] == "#### header"
  assert lines[2].startswith("| Models | Training data | Classroom eval (domain A) | "
                             "Kuka-convention kitchen eval (domain B) | Paper (Table 4)")
  assert lines[2].endswith("| Held-out demos of A; of B: action-token accuracy %, "
                           "cross-entropy (nats/token) (not in the paper) |")
  assert lines[4] == (f"| RT-1 (tiny) | Classroom (A) only | {_wilson_cell(2, 8)} | "
                      f"{_wilson_cell(0, 8)} | RT-1, Classroom: 92% / 22% | 50.0%, 2.00; 37.5%, - |")
  assert lines[5].startswith(f"| RT-1 (tiny) | Classroom (A) + Kuka-convention kitchen (B)")
  assert lines[5].endswith(f"| {_wilson_cell(1, 8)} | {_wilson_cell(3, 8)} | RT-1, "
                           "Classroom + Kuka: 90% / 39% | 50.0%, 2.00; 50.0%, - |")
  assert "timeout_no_progress" in text          # the failure-mode table follows


def test_domains_are_collected_at_the_scale(tmp_path, monkeypatch):
  # The small scale collects with its own worlds, intended labels and skill schedule; the
  # domain gives the folder, the seed offset, the dataset name and the action convention.
  calls = []
  monkeypatch.setattr(collect, "collect_demos", lambda *a, **k: calls.append((a, k)))
  hd.collect_domain(hd.DOMAINS["b"], str(tmp_path), row_training.SCALES["small"], 16, seed=3,
                    progress=False)
  (folder, tasks, episodes), options = calls[0]
  assert folder == str(tmp_path / "demos_b") and tasks == hd.DOMAINS["b"].tasks()
  assert episodes == 16
  assert options == {"num_worlds": 512, "height": 128, "width": 160, "seed": 4,
                     "labels": "intended", "schedule": "skills", "progress": False,
                     "name": "kitchen_kuka_demos", "action_convention": "kuka"}


def test_row_spec_holds_the_mixture_and_the_table_cells():
  dirs = {"a": "/demos/a", "b": "/demos/b"}
  spec = hd.row_spec(hd.MODELS[1], "/out", row_training.SCALES["cpu"], dirs, steps=7, seed=2)
  assert spec.name == "a_plus_b" and spec.workdir == "/out/a_plus_b"
  assert sorted(spec.config.data.datasets) == ["classroom", "kitchen_kuka"]
  assert spec.config.train.num_train_steps == 7 and spec.config.train.seed == 2
  assert spec.fields["data"] == hd.MODELS[1].data and spec.fields["base"] == "tiny"
  assert spec.fields["mixture"]["kitchen_kuka"] == {"weight": 1.0, "adapter": "sim_kuka",
                                                    "dataset": "/demos/b"}


def test_table_metadata_names_no_model():
  demos = {d: types.SimpleNamespace(episodes_written=5) for d in hd.DOMAINS}
  meta = hd.table_metadata(demos, 12.0)
  assert not set(meta) & {m.name for m in hd.MODELS}   # stored beside the models' rows
  assert meta["domains"]["b"]["background"] == Background.NEW_KITCHEN.label
  assert meta["domains"]["a"]["episodes_written"] == 5 and meta["collect_s"] == 12.0


def test_cli_arguments(script, capsys):
  args = script.parse_args(["--out=/tmp/x", "--models=a_plus_b", "--steps=3"])
  assert args.models == ["a_plus_b"] and args.steps == 3 and args.scale == "cpu"
  with pytest.raises(SystemExit):
    script.parse_args(["--out=/tmp/x", "--models=b_only"])
  assert "unknown ['b_only']" in capsys.readouterr().err
  with pytest.raises(SystemExit):
    script.parse_args(["--out=/tmp/x", "--episodes=-1"])
  assert "--episodes=-1" in capsys.readouterr().err
