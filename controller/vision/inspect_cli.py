"""``controller vision inspect``: run the pipeline offline on saved capture bundles.

Usage::

    controller vision inspect --calib FILE --bundle DIR [DIR ...] [--json]
        [--recipe NAME|FILE] [--cell FILE] [--classifier svm|knn]
        [--model FILE --sha256 HEX]

``--bundle`` takes bundle folders (``meta.json`` in them) or folders of bundle
folders (every subfolder holding a ``meta.json``, in name order); all are inspected
in one process (the model is loaded once).

``--recipe`` (a name in ``config/recipes/`` or a recipe file) gives everything the
running cell takes from it: the classes and their treatments (a class the recipe
ignores gets no goal and is listed as ``ignore``), the search box (height from
``vision.max_object_height_mm``, length from ``product_size``), the smallest defect,
the goal standoff, and the model file with the recipe's pin (``vision.model_sha256``).
Without it the recipe named in the first bundle's ``meta.json`` is used when
``config/recipes/<name>.yaml`` exists, else the shipped model of that product
(``config/models/<product>_<classifier>.skops``, pinned by its ``.sha256``) with
every class treated. ``--classifier`` picks the shipped model of the recipe's
product instead of the recipe's own; ``--model``/``--sha256`` another file.

The camera kind of each stereo module (colour or mono) comes from ``--cell``
(``cameras.module_kinds``), else from the first bundle's images; a bundle whose
images are of another kind is refused (exit 1).

Prints per object the status, its centroid and size (mm, B; ``null`` when
uninspected), each defect (class, score, centroid_mm, normal, area_mm2, goal,
treatment, approach direction) in the object's belt frame B, warnings (an object
reaching the search box's bounds: it may be cropped), and the CPU time the
inspection took (ms, this process's CPU on one thread); with several bundles, a
summary (counts, CPU p50 / p99).

Exit codes: **0** every bundle inspected; **1** bad input (a bundle, the calibration,
the recipe, the cell file or the model is missing, unreadable or does not fit: the
message names it; other bundles are still inspected); **3** the pipeline could not
inspect an object of a valid bundle (no object in view, ...; the reason is printed).
With several bundles the highest applies. No traceback for bad input: every error is
one line on stderr.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

EXIT_OK = 0
EXIT_BAD_INPUT = 1
EXIT_UNINSPECTED = 3
BOX_WARN_MM = 2.0
"""An object's surface this close to a bound of the search box may be cropped by it."""


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--calib", type=Path, required=True, help="calibration file")
    parser.add_argument(
        "--bundle",
        type=Path,
        nargs="+",
        required=True,
        help="bundle folders, or folders of bundle folders",
    )
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--recipe", default=None, help="recipe name or file")
    parser.add_argument("--cell", type=Path, default=None, help="cell file (camera kinds)")
    parser.add_argument("--classifier", choices=("svm", "knn"), default=None)
    parser.add_argument("--model", type=Path, default=None)
    parser.add_argument("--sha256", default=None, help="pinned digest of --model")


class InputError(Exception):
    """Bad input, named (exit 1)."""


def bundle_folders(paths: list[Path]) -> list[Path]:
    """The bundle folders of ``--bundle`` (see the module docstring).

    Raises:
        InputError: a path is neither a bundle nor holds any.
    """
    out: list[Path] = []
    for p in paths:
        if (p / "meta.json").is_file():
            out.append(p)
            continue
        if not p.is_dir():
            raise InputError(f"{p}: bundle folder not found")
        subs = sorted(q for q in p.iterdir() if (q / "meta.json").is_file())
        if not subs:
            raise InputError(f"{p}: no meta.json in it nor in any folder in it")
        out += subs
    return out


def _settings(args: argparse.Namespace, first_recipe: str, calib: Any, first: Any) -> Any:
    from controller.configuration.recipe import load_recipe
    from controller.configuration.schema import ConfigError
    from controller.vision.pipeline import REPO_ROOT, VisionSettings, default_settings
    from drivers.cameras.bundle import COLOUR

    rec = args.recipe
    path: Path | None = None
    if rec is not None:
        path = Path(rec) if rec.endswith((".yaml", ".yml")) else None
        path = path or REPO_ROOT / "config" / "recipes" / f"{rec}.yaml"
        if not path.is_file():
            raise InputError(f"recipe {rec}: {path} not found")
    else:
        cand = REPO_ROOT / "config" / "recipes" / f"{first_recipe}.yaml"
        path = cand if first_recipe and cand.is_file() else None
    if path is not None:
        try:
            recipe = load_recipe(path)
        except (ConfigError, OSError, ValueError) as exc:
            raise InputError(str(exc) if str(path) in str(exc) else f"{path}: {exc}") from None
        st = VisionSettings.from_recipe(recipe)
        if args.classifier is not None and args.classifier != st.classifier:
            shipped = default_settings(args.classifier, recipe.name.split("_")[0])
            st = replace(
                st,
                classifier=args.classifier,
                model_file=shipped.model_file,
                model_sha256=shipped.model_sha256,
            )
    else:
        product = first_recipe.split("_")[0] or "potato"
        st = default_settings(args.classifier or "svm", product)
    if args.model is not None:
        st = replace(st, model_file=str(args.model.resolve()), model_sha256=args.sha256 or "")
    n_mod = len(calib.modules)
    if args.cell is not None:
        from controller.configuration.cell import load_cell

        try:
            cell = load_cell(args.cell)
        except (ConfigError, OSError, ValueError) as exc:
            raise InputError(f"cell file {args.cell}: {exc}") from None
        kinds = tuple(str(cell.cameras.kind_of_module(m)) for m in range(n_mod))
    else:
        kinds = tuple(
            first.led_kind(m.left) if m.left < len(first.led) else COLOUR for m in calib.modules
        )
    return replace(st, camera_kinds=kinds)


def run(args: argparse.Namespace) -> int:
    try:
        return _run(args)
    except InputError as exc:
        print(f"inspect: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT


def _run(args: argparse.Namespace) -> int:
    from controller.vision.classifier import ClassifierError
    from controller.vision.pipeline import VisionPipeline
    from drivers.cameras.bundle import BundleError, load_bundle
    from drivers.cameras.model import Calibration, CalibrationError

    folders = bundle_folders(args.bundle)
    try:
        calib = Calibration.load(args.calib)
    except (CalibrationError, OSError, ValueError) as exc:
        raise InputError(f"calibration {args.calib}: {exc}") from None
    size = calib.cameras[0].size
    first = None
    for f in folders:  # the first readable bundle sets recipe and camera kinds
        try:
            first = load_bundle(f, size)
            break
        except BundleError:
            continue
    st = _settings(args, first.meta.recipe if first else "", calib, first) if first else None
    pipe = None
    if st is not None:
        try:
            pipe = VisionPipeline(calib, st)
        except ClassifierError as exc:
            raise InputError(str(exc)) from None
        except (CalibrationError, ValueError, ArithmeticError, IndexError) as exc:
            raise InputError(
                f"calibration {args.calib}: cannot set up the stereo modules ({exc}); "
                "check each module's left and right camera"
            ) from None
    code = EXIT_OK
    objects: list[dict[str, Any]] = []
    cpu: list[float] = []
    for f in folders:
        try:
            bundle = load_bundle(f, size)
            if pipe is None:
                raise BundleError(f"{f}: no readable bundle to set the pipeline up")
            pipe.check_camera_kinds(bundle)
        except BundleError as exc:
            print(f"inspect: {exc}", file=sys.stderr)
            objects.append({"bundle": str(f), "status": "bad_input", "reason": str(exc)})
            code = max(code, EXIT_BAD_INPUT)
            continue
        c0 = time.process_time()
        res = pipe.inspect(bundle)
        cpu_ms = (time.process_time() - c0) * 1e3
        cpu.append(cpu_ms)
        doc = _object_doc(f, res, cpu_ms, pipe)
        if res.status != "ok":
            code = max(code, EXIT_UNINSPECTED)
        objects.append(doc)
        if not args.json:
            _print_object(doc)
    summary = {
        "bundles": len(folders),
        "inspected": sum(1 for o in objects if o["status"] == "ok"),
        "uninspected": sum(1 for o in objects if o["status"] == "uninspected"),
        "bad_input": sum(1 for o in objects if o["status"] == "bad_input"),
        "cpu_ms_p50": _pct(cpu, 50),
        "cpu_ms_p99": _pct(cpu, 99),
        "camera_kinds": list(st.camera_kinds) if st else [],
        "model": st.model_file if st else None,
        "exit_code": code,
    }
    if args.json:
        out: dict[str, Any] = objects[0] if len(folders) == 1 and objects else {}
        if len(folders) != 1:
            out = {"objects": objects}
        out["summary"] = summary
        print(json.dumps(out, indent=2))
    elif len(folders) > 1:
        print(
            f"{summary['bundles']} bundles: {summary['inspected']} inspected, "
            f"{summary['uninspected']} uninspected, {summary['bad_input']} bad; CPU per "
            f"object p50 {summary['cpu_ms_p50']} ms, p99 {summary['cpu_ms_p99']} ms"
        )
    return code


def _pct(v: list[float], q: float) -> float | None:
    if not v:
        return None
    s = sorted(v)
    return round(s[min(len(s) - 1, int(q / 100.0 * len(s)))], 1)


def _object_doc(folder: Path, res: Any, cpu_ms: float, pipe: Any) -> dict[str, Any]:
    ok = res.status == "ok"
    doc: dict[str, Any] = {
        "bundle": str(folder),
        "object_id": res.object_id,
        "status": str(res.status),
        "reason": res.reason,
        "latency_ms": round(res.latency_ms, 1),
        "cpu_ms": round(cpu_ms, 1),
        "object": {
            "centroid_mm": _r(res.centroid_mm) if ok else None,
            "size_mm": _r(res.size_mm) if ok else None,
        },
        "defects": [
            {
                "class": g.defect_class,
                "score": round(g.score, 3),
                "centroid_mm": _r(g.surface_mm),
                "normal": _r(g.normal, 3),
                "area_mm2": round(g.area_mm2, 1),
                "uncertainty_mm": round(g.uncertainty_mm, 2),
                "goal": _r(g.goal_mm),
                "treatment": str(g.treatment),
                "approach_dir": _r(g.approach_dir, 3),
            }
            for g in res.goals
        ],
        "warnings": _box_warnings(res, pipe.settings) if ok else [],
    }
    return doc


def _box_warnings(res: Any, st: Any) -> list[str]:
    """Where the object's surface reaches the search box (it may be cropped there)."""
    import numpy as np

    pts = np.asarray(res.surface_mm)
    if pts.size == 0:
        return []
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    length = st.max_object_length_mm + 5.0
    out = []
    if hi[2] >= st.max_object_height_mm - BOX_WARN_MM:
        out.append(
            f"object reaches the search box's top (vision.max_object_height_mm = "
            f"{st.max_object_height_mm:g}): it may be cropped"
        )
    if lo[0] <= -length + BOX_WARN_MM:
        out.append(
            f"object reaches the search box's far end ({length:g} mm behind the leading "
            "edge: product_size.length_mm + margin): it may be cropped"
        )
    if max(-lo[1], hi[1]) >= st.max_object_halfwidth_mm - BOX_WARN_MM:
        out.append(
            f"object reaches the search box's side (+-{st.max_object_halfwidth_mm:g} mm): "
            "it may be cropped"
        )
    return out


def _print_object(d: dict[str, Any]) -> None:
    o = d["object"]
    print(f"{d['bundle']}: object {d['object_id']}: {d['status']} {d['reason']}".rstrip())
    if o["centroid_mm"] is not None:
        print(f"  centroid {o['centroid_mm']} mm, size {o['size_mm']} mm (B)")
    for x in d["defects"]:
        print(
            f"  {x['class']:<10} score {x['score']:.2f} centroid {x['centroid_mm']} "
            f"normal {x['normal']} area {x['area_mm2']} mm2 -> {x['treatment']} "
            f"goal {x['goal']}"
        )
    for w in d["warnings"]:
        print(f"  warning: {w}")
    print(f"  CPU {d['cpu_ms']} ms")


def _r(v: tuple[float, ...], nd: int = 2) -> list[float]:
    return [round(float(x), nd) for x in v]
