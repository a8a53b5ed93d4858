"""``controller recipe check FILE... [--cell config/cell.yaml]``: validate recipes.

Each recipe is loaded (every field's rule and the rules that tie fields together)
and then checked against the cell (the rules that need the machine). Every problem
is printed on stdout as one line ``file: path = value: rule``; a valid recipe
prints ``file: ok``.

Exit codes: 0 when every recipe is valid, 1 when one is not, 2 when the cell file
itself is invalid (then no recipe is checked and the cell's problems are printed).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TextIO

from controller.configuration.cell import CellConfig, load_cell
from controller.configuration.recipe import check_against_cell, load_recipe
from controller.configuration.schema import ConfigError, ConfigIssue

EXIT_OK = 0
EXIT_INVALID_RECIPE = 1
EXIT_INVALID_CELL = 2

DEFAULT_CELL = "config/cell.yaml"


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the arguments of ``controller recipe check`` to ``parser``."""
    parser.add_argument("files", nargs="+", metavar="FILE", help="recipe YAML file(s)")
    parser.add_argument(
        "--cell",
        default=DEFAULT_CELL,
        metavar="FILE",
        help=f"the cell the recipe must run on (default: {DEFAULT_CELL})",
    )


def recipe_issues(path: str | Path, cell: CellConfig) -> list[ConfigIssue]:
    """Every problem of the recipe file ``path`` on ``cell`` (empty when valid).

    Messages name ``path`` exactly as given. Never raises for a bad file.
    """
    display = str(path)
    try:
        recipe = load_recipe(path, display)
        check_against_cell(recipe, cell, display)
    except ConfigError as exc:
        return exc.issues
    return []


def check(files: Sequence[str | Path], cell_file: str | Path, out: TextIO | None = None) -> int:
    """Check ``files`` against the cell in ``cell_file``; print to ``out``; the exit code."""
    stream = out if out is not None else sys.stdout
    try:
        cell = load_cell(cell_file, str(cell_file))
    except ConfigError as exc:
        for issue in exc.issues:
            print(issue, file=stream)
        print(f"{cell_file}: invalid cell, no recipe checked", file=stream)
        return EXIT_INVALID_CELL
    code = EXIT_OK
    for f in files:
        issues = recipe_issues(f, cell)
        if issues:
            code = EXIT_INVALID_RECIPE
            for issue in issues:
                print(issue, file=stream)
        else:
            print(f"{f}: ok", file=stream)
    stream.flush()
    return code


def run(args: argparse.Namespace) -> int:
    """Entry point of ``controller recipe check``; returns the exit code."""
    return check(args.files, args.cell)
