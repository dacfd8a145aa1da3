"""Lazy public names for a package's ``__init__``: each is imported from its module on first use,
so importing the package stays light (torch, ipctk and the simulator load only when asked for)."""
from __future__ import annotations

import importlib


def lazy_getattr(package: str, public: dict[str, str]):
    """A module ``__getattr__`` for ``package`` that resolves ``public`` (name -> its module,
    relative to the package), caching each name in the package's namespace."""
    import sys

    def __getattr__(name: str):
        if name in public:
            value = getattr(importlib.import_module(f"{package}.{public[name]}"), name)
            setattr(sys.modules[package], name, value)
            return value
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    return __getattr__
