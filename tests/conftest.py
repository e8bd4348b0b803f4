"""Shared test set-up: the optional extras a test module needs, checked before it is imported.

A module whose extras are missing is reported as skipped (with the reason) instead of being
imported, so test files import what they use at the top, in order, with no `importorskip`
between imports. Helper modules beside the tests (`_serve_helpers`, `_ingest_helpers`,
`loader_fixtures`, `model_fixtures`) import directly: pytest puts this folder on `sys.path`.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

_SERVE = {"starlette": "dlo-data serve needs starlette (extra 'serve')",
          "uvicorn": "dlo-data serve needs uvicorn (extra 'serve')"}
_HTTP = {"aiohttp": "fsspec's http filesystem needs aiohttp"}
_TORCH = {"torch": "needs torch (extra 'torch')"}

NEEDS: dict[str, dict[str, str]] = {  # test module -> {importable module: why}
    "test_models_eval.py": _TORCH,
    "test_models_forwarddlo.py": _TORCH,
    "test_models_newton.py": _TORCH,
    "test_ray_generate.py": {"ray": "needs ray (extra 'ray')",
                             "newton": "needs Newton (extra 'sim')"},
    "test_ray_ingest.py": {"ray": "needs ray (extra 'ray')"},
    "test_remote_fetch.py": {**_SERVE, **_HTTP},
    "test_remote_resume.py": {"starlette": _SERVE["starlette"], **_HTTP},
    "test_serve_api.py": _SERVE,
    "test_serve_browser.py": {
        **_SERVE, "playwright.sync_api": "the browser test needs the playwright client"},
    "test_serve_cli.py": _SERVE,
    "test_serve_hardening.py": _SERVE,
    "test_torch_hf.py": {"datasets": "needs Hugging Face datasets (extra 'hf')"},
    "test_perception_tracking.py": {"cv2": "perception needs OpenCV (extra 'vision')",
                                    "skimage": "perception needs scikit-image (extra 'vision')"},
}


def _importable(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):  # a missing parent package of a dotted name
        return False


class _SkippedModule(pytest.Module):
    """A test module not imported because an extra it needs is missing."""

    reason = ""

    def collect(self):  # type: ignore[override]
        pytest.skip(self.reason, allow_module_level=True)


@pytest.hookimpl(tryfirst=True)
def pytest_pycollect_makemodule(module_path: Path, parent: pytest.Collector):
    missing = [why for name, why in NEEDS.get(module_path.name, {}).items()
               if not _importable(name)]
    if not missing:
        return None
    mod = _SkippedModule.from_parent(parent, path=module_path)
    mod.reason = "; ".join(missing)
    return mod
