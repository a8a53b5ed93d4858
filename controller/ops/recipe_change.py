"""Validating a recipe for a hot change: by name, against the running cell.

``cellctl recipe load NAME`` names a file ``config/recipes/NAME.yaml`` of the
project; it is loaded and checked exactly as at start-up. An invalid recipe is
refused with every error and the running recipe continues untouched; a valid one
is handed to the cell, which applies it at the next object boundary.
"""

from __future__ import annotations

from pathlib import Path

from controller.configuration.cell import CellConfig
from controller.configuration.recipe import Recipe, check_against_cell, load_recipe
from controller.configuration.schema import ConfigError


def recipe_file(name: str) -> str:
    """The project-relative path of recipe ``name``."""
    return f"config/recipes/{name}.yaml"


def load_for_change(
    cell: CellConfig, name: str, recipes_dir: Path | None = None
) -> tuple[Recipe | None, list[str]]:
    """``(recipe, [])`` when valid, ``(None, errors)`` when not (errors name file and field).

    ``recipes_dir`` replaces the project's ``config/recipes`` folder (tests, tools).
    """
    display = recipe_file(name)
    path = cell.resolve(display) if recipes_dir is None else recipes_dir / f"{name}.yaml"
    try:
        recipe = load_recipe(path, display=display)
        check_against_cell(recipe, cell, display=display)
    except ConfigError as exc:
        return None, [str(i) for i in exc.issues]
    return recipe, []
