"""The recipe's model file, as ``controller recipe check`` and a hot recipe load see it.

Both resolve it as the vision pipeline does, verify its sha256 pin, load it (only
trusted types) and refuse files outside the models folder unless the cell allows.
"""

from __future__ import annotations

import io
import shutil
from pathlib import Path

import pytest
import yaml

from controller.configuration.cell import CellConfig, load_cell
from controller.configuration.check import check
from controller.configuration.recipe import load_recipe, model_path
from controller.ops.recipe_change import load_for_change
from controller.vision.classifier import MODELS_DIR, file_sha256, pinned_sha256
from controller.vision.pipeline import VisionSettings

ROOT = Path(__file__).resolve().parents[2]
EDS_FILES = ("sim_axis.eds", "sim_belt_drive.eds", "sim_encoder.eds", "sim_io.eds")
SHIPPED = ROOT / "config" / "models" / "potato_svm.skops"
PASSWD = Path("/etc/passwd")


def make_project(tmp_path: Path, allow_outside: bool = False) -> Path:
    cfg = tmp_path / "config"
    (cfg / "eds").mkdir(parents=True)
    (cfg / "recipes").mkdir()
    text = (ROOT / "config" / "cell-one-gantry.yaml").read_text()
    assert "allow_models_outside: false" in text
    if allow_outside:
        text = text.replace("allow_models_outside: false", "allow_models_outside: true")
    (cfg / "cell.yaml").write_text(text)
    for name in ("potato.yaml", "apple.yaml"):
        shutil.copy(ROOT / "config" / "recipes" / name, cfg / "recipes" / name)
    for eds in EDS_FILES:
        (cfg / "eds" / eds).write_text("[FileInfo]\n")
    return tmp_path


def write_recipe(project: Path, model_file: str, sha256: str, name: str = "potato") -> Path:
    f = project / "config" / "recipes" / f"{name}.yaml"
    data = yaml.safe_load((ROOT / "config" / "recipes" / "potato.yaml").read_text())
    data["vision"]["model_file"] = model_file
    data["vision"]["model_sha256"] = sha256
    f.write_text(yaml.safe_dump(data, sort_keys=False))
    return f


def recipe_check(project: Path, recipe: Path) -> tuple[int, str]:
    out = io.StringIO()
    code = check([recipe], project / "config" / "cell.yaml", out)
    return code, out.getvalue()


def hot_load(project: Path, name: str = "potato") -> list[str]:
    cell = load_cell(project / "config" / "cell.yaml")
    recipe, errors = load_for_change(cell, name, project / "config" / "recipes")
    assert (recipe is None) == bool(errors)
    return errors


@pytest.fixture
def project(tmp_path: Path) -> Path:
    return make_project(tmp_path)


@pytest.fixture
def open_project(tmp_path: Path) -> Path:
    return make_project(tmp_path / "open", allow_outside=True)


def test_the_shipped_model_passes(project: Path) -> None:
    f = write_recipe(project, "config/models/potato_svm.skops", pinned_sha256(SHIPPED))
    assert recipe_check(project, f) == (0, f"{f}: ok\n")
    assert hot_load(project) == []


def test_wrong_sha256_refused(project: Path) -> None:
    wrong = "1" * 64
    f = write_recipe(project, "config/models/potato_svm.skops", wrong)
    code, out = recipe_check(project, f)
    assert code == 1
    assert out.startswith(f"{f}: vision.model_sha256 = 1111111111")
    assert f"{SHIPPED}: sha256 {pinned_sha256(SHIPPED)} differs from the pinned {wrong}" in out
    errors = hot_load(project)
    assert len(errors) == 1
    assert errors[0].startswith("config/recipes/potato.yaml: vision.model_sha256 = 1111111111")


def test_another_shipped_model_under_the_wrong_pin_refused(project: Path) -> None:
    f = write_recipe(project, "config/models/apple_svm.skops", pinned_sha256(SHIPPED))
    assert recipe_check(project, f)[0] == 1
    assert hot_load(project)


def test_truncated_model_refused(open_project: Path) -> None:
    cut = open_project / "models" / "cut.skops"
    cut.parent.mkdir()
    cut.write_bytes(SHIPPED.read_bytes()[:50_000])
    f = write_recipe(open_project, str(cut), file_sha256(cut))
    code, out = recipe_check(open_project, f)
    assert code == 1
    assert out.startswith(f"{f}: vision.model_file = ")
    assert f": {cut}: not a skops model file" in out
    errors = hot_load(open_project)
    assert len(errors) == 1 and "not a skops model file" in errors[0]


def test_passwd_outside_the_models_folder_refused(project: Path) -> None:
    if not PASSWD.is_file():
        pytest.skip("no /etc/passwd here")
    f = write_recipe(project, str(PASSWD), file_sha256(PASSWD))
    code, out = recipe_check(project, f)
    assert code == 1
    assert out == (
        f"{f}: vision.model_file = /etc/passwd: must lie in the models folder {MODELS_DIR}"
        " (the cell's vision.allow_models_outside is false)\n"
    )
    errors = hot_load(project)
    assert len(errors) == 1 and "must lie in the models folder" in errors[0]


def test_passwd_refused_even_where_outside_files_are_allowed(open_project: Path) -> None:
    if not PASSWD.is_file():
        pytest.skip("no /etc/passwd here")
    f = write_recipe(open_project, str(PASSWD), file_sha256(PASSWD))
    code, out = recipe_check(open_project, f)
    assert code == 1
    assert "vision.model_file = /etc/passwd: /etc/passwd: not a skops model file" in out
    assert hot_load(open_project)


def test_dot_dot_out_of_the_models_folder_refused(project: Path) -> None:
    if not PASSWD.is_file():
        pytest.skip("no /etc/passwd here")
    up = "../" * (len(ROOT.parts) + 2)
    rel = f"config/models/{up}etc/passwd"
    f = write_recipe(project, rel, file_sha256(PASSWD))
    code, out = recipe_check(project, f)
    assert code == 1
    assert "must lie in the models folder" in out


def test_a_copy_outside_needs_the_cell_option(project: Path, open_project: Path) -> None:
    for p in (project, open_project):
        copy = p / "models" / "mine.skops"
        copy.parent.mkdir(exist_ok=True)
        shutil.copy(SHIPPED, copy)
        write_recipe(p, str(copy), pinned_sha256(SHIPPED))
    assert hot_load(project)
    assert hot_load(open_project) == []


def test_relative_model_paths_resolve_as_the_pipeline(project: Path) -> None:
    # A project of its own with a file of the same relative name: the pipeline loads the
    # controller's model, so the check must look at that one too.
    decoy = project / "config" / "models" / "potato_svm.skops"
    decoy.parent.mkdir()
    decoy.write_bytes(b"not this one")
    f = write_recipe(project, "config/models/potato_svm.skops", pinned_sha256(SHIPPED))
    recipe = load_recipe(f)
    cell: CellConfig = load_cell(project / "config" / "cell.yaml")
    pipeline = VisionSettings(model_file=recipe.vision.model_file).model_path()
    assert model_path(recipe, cell) == pipeline
    assert pipeline == SHIPPED
    assert recipe_check(project, f)[0] == 0


def test_cell_option_is_typed(tmp_path: Path) -> None:
    p = make_project(tmp_path)
    f = p / "config" / "cell.yaml"
    f.write_text(f.read_text().replace("allow_models_outside: false", "allow_models_outside: yes"))
    out = io.StringIO()
    assert check([p / "config" / "recipes" / "potato.yaml"], f, out) == 2
    assert "vision.allow_models_outside = yes: must be true or false" in out.getvalue()
