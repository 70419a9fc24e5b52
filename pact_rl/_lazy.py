"""Lazy package exports (PEP 562): ``name -> submodule`` maps resolved on first attribute access,
so importing a package does not import its heavy submodules (HF transformers, mujoco)."""

from __future__ import annotations

import importlib


def lazy_exports(package: str, exports: dict[str, tuple[str, ...]], namespace: dict):
    """``(__getattr__, __dir__, __all__)`` for ``package``, whose ``exports`` maps each submodule
    to the names it provides; resolved values are cached in ``namespace`` (the package globals)."""
    where = {name: module for module, names in exports.items() for name in names}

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
