"""experiments.tables: the header line, the device note, the held-out token cell, and the writer's outputs
(the table with failed rows under it, the PNG only when titled, the JSON with earlier rows)."""

import json
import platform

import jax

from episode_records import summary
from robotics_transformer.experiments import tables


def test_run_header():
  line = tables.run_header("paper_table", "cpu", "48 demos of 'pick'", argv=["a.py", "--x=1"])
  assert line.startswith("#### paper_table: 20") and ", scale cpu, " in line
  assert f"{jax.devices()[0].device_kind} x {jax.device_count()}, {platform.platform()}" in line
  assert line.endswith("; 48 demos of 'pick'; `a.py --x=1`")


def test_token_cell():
  assert tables.token_cell({"accuracy": 0.5, "cross_entropy": 2.0}) == "50.0% / 2.00"
  assert tables.token_cell({"accuracy": 0.375}, ", ") == "37.5%, -"
  assert tables.token_cell({}) == "-"


def test_device_note_names_each_rows_device_only_when_they_differ():
  here = tables.device_name()
  kind, count = here.rsplit(" x ", 1)
  assert kind == jax.devices()[0].device_kind and int(count) == len(jax.devices())
  same = [{"row": "rt1", "device": here}, {"row": "bcz", "device": here}]
  assert tables.device_note(same, here) == ""
  elsewhere = [{"row": "rt1", "device": "H100 x 1"}, {"row": "bcz", "device": "H100 x 1"}]
  assert tables.device_note(elsewhere, here) == (
      f"Every row was measured on H100 x 1; the header names this run's device ({here}).\n")
  mixed = [{"row": "rt1", "device": "NVIDIA H100 80GB HBM3 x 1"}, {"row": "bcz", "device": here},
           {"row": "gato"}]
  note = tables.device_note(mixed, here)
  assert (f"rt1: NVIDIA H100 80GB HBM3 x 1; bcz: {here}; gato: not recorded" in note
          and note.endswith("\n"))


def _markdown(rows, header):
  return header + "\n" + "".join(f"| {r['row']} |\n" for r in rows)


def test_writer_outputs(tmp_path):
  writer = tables.TableWriter(str(tmp_path / "out"), "t", "#### t", _markdown,
                              chart_title="bars", metadata={"collect_s": 1.0})
  assert writer.json_path == str(tmp_path / "out" / "t.json")
  empty = writer.write([], {"gato": "RuntimeError: boom"})
  assert empty == ("#### t\n\nNo row finished.\n\nFailed rows (not in the table; a rerun "
                   "retries them):\n\n- gato: RuntimeError: boom\n")
  assert not (tmp_path / "out" / "t.json").exists() and not (tmp_path / "out" / "t.png").exists()
  rt1 = {"row": "rt1", "results": summary("rt1", (True,)), "config": {}}
  old = {"row": "bcz", "results": summary("bcz", (False,)), "config": {}}
  table = writer.write([rt1], {}, earlier=[old])
  assert table == "#### t\n| rt1 |\n" == (tmp_path / "out" / "t.md").read_text()
  assert (tmp_path / "out" / "t.png").read_bytes()[:4] == b"\x89PNG"
  saved = json.loads((tmp_path / "out" / "t.json").read_text())
  assert [r["agent"] for r in saved["results"]] == ["rt1", "bcz"]   # earlier: JSON only
  assert saved["metadata"]["collect_s"] == 1.0
  untitled = tables.TableWriter(str(tmp_path / "plain"), "t", "#### t", _markdown)
  untitled.write([rt1], {})
  assert not (tmp_path / "plain" / "t.png").exists()
