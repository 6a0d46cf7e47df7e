"""Checking a mapping: every kind of disagreement is reported, with the names."""

import numpy as np
import pytest

from robotics_transformer.checkpoints import variable_mapping
from robotics_transformer.film_efficientnet.keras_layout import Layout, Target

EXPECTED = {"params/conv/kernel": (3, 3, 1, 8), "params/dense/kernel": (4, 2),
            "batch_stats/bn/mean": (8,)}
MAPPING = {"dw": Target("params", ("conv", "kernel"), Layout.DEPTHWISE),
           "d": Target("params", ("dense", "kernel")),
           "m": Target("batch_stats", ("bn", "mean")),
           "count": None}
SOURCE = {"dw": (3, 3, 8, 1), "d": (4, 2), "m": (8,), "count": ()}


def test_consistent_mapping_passes_and_assembles():
  variable_mapping.check_mapping("src", SOURCE, MAPPING, EXPECTED)
  values = {n: np.full(s, i, np.float64) for i, (n, s) in enumerate(SOURCE.items())}
  values["dw"] = np.arange(72, dtype=np.float32).reshape(3, 3, 8, 1)
  out = variable_mapping.assemble(MAPPING, values.__getitem__)
  assert out["params"]["conv"]["kernel"].shape == (3, 3, 1, 8)
  np.testing.assert_array_equal(out["params"]["conv"]["kernel"][1, 2, 0], values["dw"][1, 2, :, 0])
  assert out["batch_stats"]["bn"]["mean"].dtype == np.float32
  assert "count" not in str(out)


def test_every_problem_is_listed():
  source = dict(SOURCE, extra=(1,), d=(4, 3))
  del source["m"]
  with pytest.raises(variable_mapping.MappingError) as info:
    variable_mapping.check_mapping("src", source, MAPPING, EXPECTED)
  err = info.value
  assert err.unmapped == ["extra"] and err.missing == ["m"]
  assert list(err.mismatched) == ["d"] and "(4, 3)" in err.mismatched["d"]
  assert err.uncovered == []  # bn/mean is reported once, as missing.
  text = str(err)
  assert "1 unmapped source variables" in text and "extra" in text
  assert "model expects (4, 2)" in text


def test_uncovered_model_variables_and_dtypes():
  mapping = {k: v for k, v in MAPPING.items() if k != "m"}
  source = {k: v for k, v in SOURCE.items() if k != "m"}
  with pytest.raises(variable_mapping.MappingError) as info:
    variable_mapping.check_mapping("src", source, mapping, EXPECTED,
                                   source_dtypes={"dw": "float32", "d": "int32"})
  assert info.value.uncovered == ["batch_stats/bn/mean"]
  assert "dtype int32" in info.value.mismatched["d"]


def test_bad_depthwise_shape_and_unknown_target():
  mapping = dict(MAPPING, d=Target("params", ("nope", "kernel")))
  source = dict(SOURCE, dw=(3, 3, 8, 2))
  with pytest.raises(variable_mapping.MappingError) as info:
    variable_mapping.check_mapping("src", source, mapping, EXPECTED)
  assert "(k, k, C, 1)" in info.value.mismatched["dw"]
  assert "does not have" in info.value.mismatched["d"]


def test_film_efficientnet_imports_nothing_of_the_checkpoints_package():
  """The converters in checkpoints/ build on film_efficientnet's layout, never the reverse
  (no import cycle between the two packages); function-level imports count too."""
  import ast
  import pathlib
  folder = pathlib.Path(__file__).resolve().parents[1] / "film_efficientnet"
  found = []
  for path in sorted(folder.glob("*.py")):
    for node in ast.walk(ast.parse(path.read_text())):
      names = ([node.module or ""] if isinstance(node, ast.ImportFrom) else
               [a.name for a in node.names] if isinstance(node, ast.Import) else [])
      if isinstance(node, ast.ImportFrom) and node.module == "robotics_transformer":
        names = [f"robotics_transformer.{a.name}" for a in node.names]
      found += [f"{path.name}: {n}" for n in names
                if n.startswith("robotics_transformer.checkpoints")]
  assert len(list(folder.glob("*.py"))) > 5 and found == []
