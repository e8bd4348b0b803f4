"""Optional dependencies of the perception stage, imported on first use with a clear error."""

from __future__ import annotations

import importlib
import sys
from types import ModuleType

from dlo_data.errors import MissingDependencyError


def require(module: str, package: str, extra: str = "vision") -> ModuleType:
    """Import `module` or say which package (and dlo-data extra) provides it.

    A module already imported comes straight from sys.modules: the stages ask for OpenCV a
    few dozen times a frame, and importlib's lookup cost ~10 us each time."""
    mod = sys.modules.get(module)
    if mod is not None:
        return mod
    try:
        return importlib.import_module(module)
    except ImportError as e:
        raise MissingDependencyError(
            f"perception needs {package!r} ({e}); install it with "
            f"`pip install 'dlo-data[{extra}]'` or `pip install {package}`"
        ) from None


def load_classical() -> None:
    """Import what the classical stages use (seconds on a cold start, once per process), so
    that no frame's time budget pays for it."""
    require("cv2", "opencv-python-headless")
    require("skimage.morphology", "scikit-image")
    import scipy.ndimage  # noqa: F401
