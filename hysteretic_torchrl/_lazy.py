"""Lazy package exports: a package's names are imported on first use, so that importing a light
module of the package (a config, the learner registry) does not load torch; and the old names
of modules that moved."""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import importlib.util
import sys
import types
from collections.abc import Callable


def lazy_exports(package: str, exports: dict[str, str]) -> tuple[Callable, Callable]:
    """``(__getattr__, __dir__)`` for ``package`` whose name ``n`` lives in the submodule
    ``exports[n]`` (PEP 562)."""

    def __getattr__(name: str):
        if name not in exports:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        return getattr(importlib.import_module(f"{package}.{exports[name]}"), name)

    def __dir__() -> list[str]:
        return sorted(exports)

    return __getattr__, __dir__


class _Moved(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Old module names served by the modules they moved to (the same module objects, so a
    name patched through either is patched in both)."""

    def __init__(self, moved: dict[str, str]) -> None:
        self.moved = moved

    def find_spec(self, name: str, path: object = None, target: object = None):
        if name not in self.moved:
            return None
        return importlib.util.spec_from_loader(name, self)

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> types.ModuleType:
        return importlib.import_module(self.moved[spec.name])

    def exec_module(self, module: types.ModuleType) -> None:
        pass  # imported whole by create_module


def moved_modules(moved: dict[str, str]) -> None:
    """Keep ``import old`` working for each ``{old: new}`` module that moved (loaded on
    first import of the old name, as the new one)."""
    sys.meta_path.insert(0, _Moved(moved))
