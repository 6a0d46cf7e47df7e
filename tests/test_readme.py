"""The README's "Measured results" table: every row names its record, and every record it
names exists (a file under benchmarks/results/ or docs/, or a test that measures it in CI)."""

from __future__ import annotations

import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[1]
RECORD_FOLDERS = ("benchmarks/results", "docs")


def results_table(readme: str) -> list[dict[str, str]]:
  """The rows (header -> cell) of the first table under ``## Measured results``."""
  section = readme.split("\n## Measured results\n", 1)[1].split("\n## ", 1)[0]
  lines = [line for line in section.splitlines() if line.startswith("|")]
  cells = [[c.strip() for c in line.strip("|").split("|")] for line in lines]
  header, rows = cells[0], cells[2:]
  assert set(cells[1]) <= {"---", "---:", ":---", ":---:"}, cells[1]
  return [dict(zip(header, row, strict=True)) for row in rows]


def resolve(path: str, previous: str | None, root: pathlib.Path) -> pathlib.Path | None:
  """Where a record path of the table points: as written from the repository root, in the
  folder of the cell's previous path (``tests/a.py``, ``b.py``), or in a record folder."""
  folders = [""] + ([str(pathlib.PurePosixPath(previous).parent)] if previous else [])
  for folder in folders + list(RECORD_FOLDERS):
    candidate = root / folder / path
    if candidate.is_file():
      return candidate
  return None


def record_problems(readme: str, root: pathlib.Path) -> list[str]:
  """One line per row whose records are missing, or none of which lies in a record folder."""
  problems = []
  for row in results_table(readme):
    paths = re.findall(r"`([^`]+)`", row["record"])
    previous, in_record_folder = None, False
    for path in paths:
      found = resolve(path, previous, root)
      if found is None:
        problems.append(f"{row['what'][:60]}: {path} not found")
      else:
        relative = found.relative_to(root).as_posix()
        in_record_folder |= relative.startswith(tuple(f + "/" for f in RECORD_FOLDERS))
      previous = path if "/" in path else previous
    if not in_record_folder:
      problems.append(f"{row['what'][:60]}: no record under {' or '.join(RECORD_FOLDERS)}")
  return problems


def test_every_results_row_names_records_that_exist():
  readme = (ROOT / "README.md").read_text()
  assert len(results_table(readme)) > 10
  assert record_problems(readme, ROOT) == []


def test_record_problems_of_a_hand_built_readme(tmp_path):
  (tmp_path / "benchmarks" / "results").mkdir(parents=True)
  (tmp_path / "benchmarks" / "results" / "run.md").write_text("x")
  (tmp_path / "tests").mkdir()
  (tmp_path / "tests" / "test_a.py").write_text("x")
  (tmp_path / "tests" / "test_b.py").write_text("x")
  readme = ("# r\n\n## Measured results\n\ntext\n\n"
            "| what | figure | hardware | record |\n| --- | --- | --- | --- |\n"
            "| ok | 1 | cpu | `run.md` |\n"
            "| missing | 2 | cpu | `run.md`, `gone.md` |\n"
            "| tests only | 3 | cpu | `tests/test_a.py`, `test_b.py` |\n"
            "| nothing | 4 | cpu | |\n"
            "\n## Next\n\n| what | figure | hardware | record |\n| --- | --- | --- | --- |\n"
            "| later table | 5 | cpu | `absent.md` |\n")
  assert record_problems(readme, tmp_path) == [
      "missing: gone.md not found",
      "tests only: no record under benchmarks/results or docs",
      "nothing: no record under benchmarks/results or docs",
  ]
