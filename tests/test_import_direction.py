"""The dependency direction inside pipeline: the runner (pipeline.study) imports the steps, never the reverse.

A step module is every module of ``pipeline`` outside ``pipeline.study`` except ``pipeline.__main__``
(the thin entry point of ``python -m pipeline``). Two checks: no step module names the runner in
any import statement (also those inside functions, which run only when called), and importing the
step modules one after the other in a fresh interpreter loads no ``pipeline.study`` module. One
interpreter serves for all of them: importing a module loads a superset of what it loads alone, so
if nothing of the runner is loaded after all of them, none loads it alone; the first import after
which a runner module appears is the one that pulled it in, and it is named.
"""

from __future__ import annotations

import ast
import json
import pkgutil
import subprocess
import sys
from pathlib import Path

import pipeline

RUNNER = "pipeline.study"
ROOT = Path(pipeline.__file__).parent


def _is_runner(name: str) -> bool:
    return name == RUNNER or name.startswith(RUNNER + ".")


def step_modules() -> list[str]:
    """Every module of pipeline outside the runner and the ``python -m pipeline`` entry point."""
    names = [m.name for m in pkgutil.walk_packages(pipeline.__path__, "pipeline.")]
    return ["pipeline", *sorted(n for n in names if not _is_runner(n) and n != "pipeline.__main__")]


def _source(module: str) -> Path:
    parts = module.split(".")[1:]
    package = ROOT.joinpath(*parts) / "__init__.py"
    return package if package.exists() else ROOT.joinpath(*parts[:-1], parts[-1] + ".py")


def _imported_names(path: Path) -> list[str]:
    """Every module named by an import statement of the file, at any depth (``from pipeline import
    study`` counts as ``pipeline.study``)."""
    names = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module:
            names += [node.module] + [f"{node.module}.{alias.name}" for alias in node.names]
    return names


def test_the_step_modules_are_found():
    steps = step_modules()
    for expected in ("pipeline.pnlss", "pipeline.lpv", "pipeline.lft", "pipeline.coverage_data",
                     "pipeline.cfnn.training", "pipeline.iqc.ipm"):
        assert expected in steps
    assert not any(_is_runner(m) for m in steps) and "pipeline.__main__" not in steps


def test_no_step_module_names_the_runner_in_an_import():
    offenders = {m: [n for n in _imported_names(_source(m)) if _is_runner(n)] for m in step_modules()}
    assert {m: n for m, n in offenders.items() if n} == {}
    # the scan sees the runner where it is imported: the entry point does
    assert any(_is_runner(n) for n in _imported_names(ROOT / "__main__.py"))


_PROBE = """
import importlib, json, sys
first = {}
for name in json.loads(sys.argv[1]):
    importlib.import_module(name)
    for loaded in sorted(sys.modules):
        if (loaded == "pipeline.study" or loaded.startswith("pipeline.study.")) and loaded not in first:
            first[loaded] = name
print(json.dumps(first))
"""


def _runner_modules_loaded(modules: list[str]) -> dict[str, str]:
    """Runner module -> the first of ``modules`` after whose import it was loaded (fresh interpreter)."""
    out = subprocess.run([sys.executable, "-c", _PROBE, json.dumps(modules)], capture_output=True,
                         text=True, timeout=600, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_importing_every_step_module_loads_no_runner_module():
    assert _runner_modules_loaded(step_modules()) == {}
    # the probe sees a runner module when one is loaded
    assert _runner_modules_loaded(["pipeline.__main__"])["pipeline.study.command"] == "pipeline.__main__"
