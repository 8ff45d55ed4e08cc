"""Loading a script of ``benchmarks/perf/`` (not a package) as a module, for its tests."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType

PERF = Path(__file__).resolve().parents[1] / "benchmarks" / "perf"


def load_perf_script(name: str) -> ModuleType:
    """The module of ``benchmarks/perf/{name}.py``."""
    spec = importlib.util.spec_from_file_location(name, PERF / f"{name}.py")
    if spec is None or spec.loader is None:
        raise ImportError(f"{PERF / name}.py: not a loadable Python file")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
