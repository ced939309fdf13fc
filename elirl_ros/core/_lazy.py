"""Lazy package attributes (PEP 562): a package's names import their module on first use."""

import importlib
import sys
from typing import Any, Callable, List, Mapping, Tuple


def lazy_attributes(package: str, where: Mapping[str, str]
                    ) -> Tuple[Callable[[str], Any], Callable[[], List[str]]]:
    """
    Return ``(__getattr__, __dir__)`` for ``package``'s namespace.

    ``where[name]`` is the submodule of ``package`` that defines ``name``; the
    submodule is imported when the name is first used, and the value is then kept
    in the package's namespace (later lookups do not come here).
    """
    def __getattr__(name: str) -> Any:
        """Import the module of a lazy name, keep and return its value."""
        module = where.get(name)
        if module is None:
            raise AttributeError(f'module {package!r} has no attribute {name!r}')
        value = getattr(importlib.import_module(f'{package}.{module}'), name)
        setattr(sys.modules[package], name, value)
        return value

    def __dir__() -> List[str]:
        """List the package's names, the lazy ones included."""
        return sorted(set(vars(sys.modules[package])) | set(where))

    return __getattr__, __dir__
