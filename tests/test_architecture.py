"""Architecture contracts: import layering, no import cycles, module sizes, private names.

The import contracts are written in ``pyproject.toml`` (``[tool.importlinter]``) and
checked here with import-linter, as ``.venv/bin/lint-imports`` does on its own: what
``scanner`` may import (never the calibration routines, the simulator or the tests), the
layers inside ``scanner``, and that scans, calibration and the simulator reach devices only
through their written contracts.  The rest uses grimp (the import graph import-linter is
built on) and :mod:`ast`:

* no import cycle between any two modules of ``scanner``, ``calibration`` and ``sim``;
* no module of theirs over :data:`MAX_LINES` lines;
* no ``from X import _name`` where X is another module of the project (a private name is
  private to its module);
* ``import scanner`` loads nothing heavy (OpenCV, Open3D, ...) when ``scanner/__init__.py``
  gives its API lazily.

Without import-linter installed (``pip install -e '.[test]'``) the import checks are
skipped, except under ``CI=true``, where they fail.
"""

from __future__ import annotations

import ast
import importlib.util
import itertools
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: The shipped packages: checked for cycles, sizes and private names.
PACKAGES = ("scanner", "calibration", "sim")
#: Importers checked for private names: the packages and the tests.
PRIVATE_NAME_IMPORTERS = (*PACKAGES, "tests")
MAX_LINES = 800
#: Modules ``import scanner`` must not load (each costs a large part of a second or more).
HEAVY = ("open3d", "cv2", "matplotlib", "scipy", "pygame", "linuxpy")
ON_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")


def _require(module: str) -> None:
    """Skip without `module`; under CI fail instead, since nothing may be skipped there."""
    if importlib.util.find_spec(module) is not None:
        return
    message = f"{module} is not installed (pip install -e '.[test]')"
    if ON_CI:
        pytest.fail(f"{message}; under CI=true the architecture checks are not skipped")
    pytest.skip(message)


def _module_files(packages: tuple[str, ...] = PACKAGES) -> dict[str, Path]:
    """Module name -> source file, for every ``.py`` file under the packages.

    Linked folders are not followed: ``scanner/firmware`` is the top-level ``firmware/``
    (C sources as package data), and its ``build/`` is make output.
    """
    files: dict[str, Path] = {}
    for package in packages:
        for folder, dirs, names in os.walk(ROOT / package):
            dirs[:] = sorted(d for d in dirs if d != "__pycache__" and not d.startswith("."))
            for name in sorted(names):
                if not name.endswith(".py"):
                    continue
                path = Path(folder, name)
                parts = list(path.relative_to(ROOT).with_suffix("").parts)
                if parts[-1] == "__init__":
                    parts.pop()
                files[".".join(parts)] = path
    return files


def _relative(path: Path) -> str:
    return path.relative_to(ROOT).as_posix()


# -- import contracts (pyproject.toml) ---------------------------------------------------


def test_import_contracts() -> None:
    _require("importlinter")
    script = Path(sys.executable).with_name("lint-imports")
    if script.exists():
        command = [str(script)]
    else:  # the same entry point, for an interpreter without the console script beside it
        command = [sys.executable, "-c", "import sys; from importlinter.cli import "
                   "lint_imports_command; sys.exit(lint_imports_command())"]
    env = {**os.environ, "COLUMNS": "200", "NO_COLOR": "1", "TERM": "dumb"}
    run = subprocess.run([*command, "--no-cache", "--no-logo", "pyproject.toml"], cwd=ROOT,
                         env=env, capture_output=True, text=True, timeout=300, check=False)
    report = (run.stdout + run.stderr).strip()
    if run.returncode != 0 or "BROKEN" in report or " KEPT" not in report:
        pytest.fail(f"import contracts broken (lint-imports, pyproject.toml):\n{report}",
                    pytrace=False)


# -- import cycles (grimp) ---------------------------------------------------------------


@pytest.fixture(scope="module")
def graph():
    _require("grimp")
    import grimp

    return grimp.build_graph(*PACKAGES, include_external_packages=False, cache_dir=None)


def _describe_chain(graph, chain: tuple[str, ...]) -> str:
    hops = []
    for importer, imported in itertools.pairwise(chain):
        lines = sorted({d["line_number"] for d in
                        graph.get_import_details(importer=importer, imported=imported)})
        where = f" (l.{', '.join(map(str, lines))})" if lines else ""
        hops.append(f"{importer} -> {imported}{where}")
    return "\n    ".join(hops)


def test_no_import_cycles(graph) -> None:
    """For every direct import A -> B, B must not lead back to A (directly or not)."""
    cycles: dict[frozenset[str], str] = {}
    for importer in sorted(graph.modules):
        for imported in sorted(graph.find_modules_directly_imported_by(importer)):
            back = graph.find_shortest_chain(importer=imported, imported=importer)
            if not back:
                continue
            cycle = (importer, *back)
            key = frozenset(cycle)
            if key not in cycles:
                cycles[key] = _describe_chain(graph, cycle)
    if cycles:
        pytest.fail("import cycles:\n" + "\n".join(
            f"  {description}" for description in sorted(cycles.values())), pytrace=False)


# -- module sizes ------------------------------------------------------------------------


def test_no_module_over_max_lines() -> None:
    too_long = []
    for path in _module_files().values():
        lines = len(path.read_text(encoding="utf-8").splitlines())
        if lines > MAX_LINES:
            too_long.append(f"  {_relative(path)}: {lines} lines")
    if too_long:
        pytest.fail(f"modules over {MAX_LINES} lines (split them by role):\n"
                    + "\n".join(sorted(too_long)), pytrace=False)


# -- private names -----------------------------------------------------------------------


def _imported_from(module: str, path: Path, node: ast.ImportFrom) -> str | None:
    """The absolute name of the module ``node`` imports from (relative imports resolved)."""
    if not node.level:
        return node.module
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    if node.level - 1 > len(package):
        return None
    base = package[:len(package) - (node.level - 1)]
    return ".".join([*base, *([node.module] if node.module else [])])


def _is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def test_no_private_names_imported_across_modules() -> None:
    roots = set(PRIVATE_NAME_IMPORTERS)
    found = []
    for module, path in sorted(_module_files(PRIVATE_NAME_IMPORTERS).items()):
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for node in ast.walk(tree):
            if not isinstance(node, ast.ImportFrom):
                continue
            source = _imported_from(module, path, node)
            if source is None or source == module or source.split(".")[0] not in roots:
                continue
            for alias in node.names:
                if _is_private(alias.name):
                    found.append(f"  {_relative(path)}:{node.lineno}: "
                                 f"from {source} import {alias.name}")
    if found:
        pytest.fail("private names imported from another module (make them public, "
                    "or move the code that needs them):\n" + "\n".join(found), pytrace=False)


# -- a light `import scanner` ------------------------------------------------------------


def _defines_lazy_api(init: Path) -> bool:
    tree = ast.parse(init.read_text(encoding="utf-8"))
    return any(isinstance(node, ast.FunctionDef) and node.name == "__getattr__"
               for node in tree.body)


def _loaded_by(statements: str, modules: tuple[str, ...]) -> list[str]:
    """Which of ``modules`` a fresh interpreter has loaded after running ``statements``."""
    code = (f"import sys; {statements}; "
            f"print(' '.join(m for m in {modules!r} if m in sys.modules))")
    run = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                         text=True, timeout=120, check=False)
    assert run.returncode == 0, run.stderr
    return run.stdout.split()


def test_import_scanner_loads_nothing_heavy() -> None:
    init = ROOT / "scanner" / "__init__.py"
    if not _defines_lazy_api(init):
        pytest.skip("scanner/__init__.py gives no lazy API (no module __getattr__)")
    loaded = _loaded_by("import scanner", HEAVY)
    assert not loaded, f"`import scanner` loads {', '.join(loaded)} (import them on first use)"


def test_the_command_line_parser_loads_nothing_heavy() -> None:
    # Every command's parser (plugins included) is built on each `triscan ...`: what it
    # imports is paid by `triscan --help` and by every command before it starts work.
    loaded = _loaded_by("from scanner.cli.main import build_parser; build_parser()",
                        (*HEAVY, "dask", "distributed", "numba"))
    assert not loaded, f"building triscan's parser loads {', '.join(loaded)}"


def test_the_scan_loops_load_no_scipy_ndimage_before_they_need_it() -> None:
    # A scan's start (and a refusal of its options) imports the scan loops; scipy.ndimage,
    # used only by numpy fallbacks, costs 0.2 s here and seconds on a small board computer.
    loaded = _loaded_by("import scanner.pipeline.laser_scan, scanner.pipeline.structured_scan",
                        ("scipy.ndimage",))
    assert not loaded, "the scan loops import scipy.ndimage at start"
