"""The README's quality-and-time table, made from ``fit_bench`` result files (``bench/results/``).

    .venv/bin/python bench/results_table.py                  # print the README's table from its files
    .venv/bin/python bench/results_table.py --write          # rewrite it in README.md in place
    .venv/bin/python bench/results_table.py --check          # exit 1 if README.md's table is not its output
    .venv/bin/python bench/results_table.py FILE.json ...    # a table from these result files

The README names its result files in a marker comment, and the table lies between it and the
closing marker::

    <!-- results-table: fit_bench-readme.json fit_bench-readme-standard-off.json -->
    ...
    <!-- /results-table -->

Rows are the subjects, columns each preset with pose optimisation on and off, cells IoU /
Chamfer-L2 cm / NC of seed 0 with the default capture (no ``--true-poses``, ``--phenotype`` and
so on); the last row is the fit's minutes over the subjects. A cell comes from the first file
that has it. Below the table one line per file says which columns it gave, where and how it was
measured, so a table that mixes runs says so.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from result_file import RESULTS, read_result

README = RESULTS.parent.parent / "README.md"
MARKER = re.compile(r"<!-- results-table: (?P<files>[^>]*?) -->\n(?P<table>.*?)<!-- /results-table -->", re.S)
SUBJECTS = ("skirt", "trousers", "top")
PRESETS = ("fast", "standard", "best")


def _minutes(rows: list[dict]) -> str:
    """The fit's minutes over ``rows``: min–max of their ``fit_min`` (or of the ranges transcribed)."""
    values = []
    for row in rows:
        if row.get("fit_min") is not None:
            values.append(row["fit_min"])
        values += row.get("fit_min_range") or []
    if not values:
        return "–"
    low, high = min(values), max(values)
    return f"{low:.1f}" if low == high else f"{low:.1f}–{high:.1f}"


def render(paths: list[Path]) -> str:
    """The Markdown table (and its source lines) of the ``fit_bench`` result files ``paths``."""
    cells: dict[tuple[str, str, bool], tuple[dict, int]] = {}
    records = [read_result(path) for path in paths]
    for number, (path, record) in enumerate(zip(paths, records)):
        if record["bench"] != "fit_bench":
            raise ValueError(f"{path}: a {record['bench']} result, not fit_bench's")
        for row in record["figures"]:
            if row.get("seed", 0) != 0 or row.get("variant") or row.get("subject") not in SUBJECTS:
                continue
            cells.setdefault((row["subject"], row["preset"], bool(row["pose_opt"])), (row, number))
    columns = [(preset, on) for preset in PRESETS for on in (True, False)
               if any((subject, preset, on) in cells for subject in SUBJECTS)]
    subjects = [subject for subject in SUBJECTS if any((subject, *column) in cells for column in columns)]
    if not columns:
        raise ValueError("no seed-0 fit_bench figures in " + ", ".join(str(path) for path in paths))
    marks = "abcdefghijklmnopqrstuvwxyz"
    sources = {column: sorted({cells[(s, *column)][1] for s in subjects if (s, *column) in cells})
               for column in columns}
    several = len({number for numbers in sources.values() for number in numbers}) > 1

    def header(column: tuple[str, bool]) -> str:
        preset, on = column
        mark = f" ({','.join(marks[n] for n in sources[column])})" if several else ""
        return f"`{preset}` {'on' if on else 'off'}{mark}"

    lines = ["| subject | " + " | ".join(header(column) for column in columns) + " |",
             "|---|" + "---|" * len(columns)]
    for subject in subjects:
        row_cells = []
        for column in columns:
            found = cells.get((subject, *column))
            row_cells.append("–" if found is None else
                             f"{found[0]['iou']:.3f} / {found[0]['chamfer_l2_cm']:.2f} / {found[0]['nc']:.3f}")
        lines.append(f"| {subject} | " + " | ".join(row_cells) + " |")
    lines.append("| fit, minutes | " + " | ".join(
        _minutes([cells[(s, *column)][0] for s in subjects if (s, *column) in cells]) for column in columns) + " |")
    lines.append("")
    for number, (path, record) in enumerate(zip(paths, records)):
        given = [column for column in columns if number in sources[column]]
        if not given:
            continue
        label = f"({marks[number]}) " if several else ""
        what = ", ".join(f"`{preset}` {'on' if on else 'off'}" for preset, on in given)
        source = record["source"].replace("from README", "from an earlier README")
        lines.append(f"{label}{what}: `bench/results/{Path(path).name}`, {source}, "
                     f"{record['date'][:10]}, {record['machine']}, `{record['command']}`.")
    return "\n".join(lines) + "\n"


def readme_table(text: str) -> tuple[re.Match, list[Path]]:
    """The README's marker match and the result files it names."""
    match = MARKER.search(text)
    if match is None:
        raise ValueError("README.md has no '<!-- results-table: FILE ... -->' ... '<!-- /results-table -->' block")
    return match, [RESULTS / name for name in match["files"].split()]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="*", type=Path, help="fit_bench result files (default: those README.md names)")
    parser.add_argument("--readme", type=Path, default=README)
    action = parser.add_mutually_exclusive_group()
    action.add_argument("--write", action="store_true", help="rewrite the README's table in place")
    action.add_argument("--check", action="store_true", help="exit 1 if the README's table is not this output")
    args = parser.parse_args()
    if args.files and (args.write or args.check):
        parser.error("--write and --check use the files the README names; give no FILE")
    if args.files:
        print(render(args.files), end="")
        return
    text = args.readme.read_text(encoding="utf-8")
    match, paths = readme_table(text)
    table = render(paths)
    if args.check:
        if match["table"] != table:
            print(f"{args.readme}: its results table is not what bench/results_table.py makes; run it with --write")
            sys.exit(1)
        return
    if args.write:
        args.readme.write_text(text[:match.start("table")] + table + text[match.end("table"):], encoding="utf-8")
        print(f"table rewritten in {args.readme}")
        return
    print(table, end="")


if __name__ == "__main__":
    main()
