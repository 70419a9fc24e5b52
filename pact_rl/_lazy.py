"""Lazy package exports (PEP 562): ``name -> submodule`` maps resolved on first attribute access,
so importing a package does not import its heavy submodules (HF transformers, mujoco).

A name exported from a submodule *of the same name* (``pact_rl.collectors.evaluate``, the function,
lives in ``pact_rl/collectors/evaluate.py``) would otherwise resolve to whichever the import system
bound last: importing the submodule binds the module under that name on the package. The package
therefore keeps the exported object there, as an eager ``from .evaluate import evaluate`` in
``__init__`` would: ``pact_rl.collectors.evaluate(...)`` is the function whatever was imported
first. The submodule stays importable by its dotted name (``from pact_rl.collectors.evaluate
import EvalConfig``; ``importlib.import_module("pact_rl.collectors.evaluate")``).
"""

from __future__ import annotations

import importlib
import sys
import types


class _LazyPackage(types.ModuleType):
    """A package module that keeps an exported object over a same-named submodule."""

    _shadowed: frozenset = frozenset()

    def __setattr__(self, name, value):
        if (name in self._shadowed and isinstance(value, types.ModuleType)
                and value.__name__ == f"{self.__name__}.{name}"):
            value = getattr(value, name)  # the import system binding the submodule: keep the export
        super().__setattr__(name, value)


def lazy_exports(package: str, exports: dict[str, tuple[str, ...]], namespace: dict):
    """``(__getattr__, __dir__, __all__)`` for ``package``, whose ``exports`` maps each submodule
    to the names it provides; resolved values are cached in ``namespace`` (the package globals)."""
    where = {name: module for module, names in exports.items() for name in names}
    shadowed = frozenset(name for name, module in where.items() if name == module)
    if shadowed:
        module = sys.modules[package]
        module.__class__ = _LazyPackage
        object.__setattr__(module, "_shadowed", shadowed)

    def __getattr__(name: str):
        module = where.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(f"{package}.{module}"), name)
        namespace[name] = value
        return value

    def __dir__():
        return sorted(set(namespace) | set(where))

    return __getattr__, __dir__, sorted(where)
