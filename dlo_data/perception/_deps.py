"""Optional dependencies of the perception stage, imported on first use with a clear error."""

from __future__ import annotations

import importlib
from types import ModuleType

from dlo_data.errors import MissingDependencyError


def require(module: str, package: str, extra: str = "vision") -> ModuleType:
    """Import `module` or say which package (and dlo-data extra) provides it."""
    try:
        return importlib.import_module(module)
    except ImportError as e:
        raise MissingDependencyError(
            f"perception needs {package!r} ({e}); install it with "
            f"`pip install 'dlo-data[{extra}]'` or `pip install {package}`"
        ) from None
