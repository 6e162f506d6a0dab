"""Public names of a package loaded on first use (PEP 562 module `__getattr__`), so that
importing the package imports none of the heavy dependencies its modules need."""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any


def lazy_attributes(
    package: str, names: dict[str, str], namespace: dict[str, Any]
) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """(`__getattr__`, `__dir__`) for `package`: `names` maps a public name to the module
    defining it; a resolved name is cached in `namespace` (the package's globals), so
    later look-ups skip `__getattr__`."""

    def getattr_(name: str) -> Any:
        module = names.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(module), name)
        namespace[name] = value
        return value

    def dir_() -> list[str]:
        return sorted(set(namespace.get("__all__", ())) | set(names))

    return getattr_, dir_
