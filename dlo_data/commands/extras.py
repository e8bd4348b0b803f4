"""Which optional extra each command needs, checked before the command does any work.

A command run in an installation without its extra used to fail in four different ways: a
38-line ModuleNotFoundError traceback (train, eval without torch), a one-line hint with exit 1
(view, plot), every recording reported as bad (rgbd ingest without Pillow), or a failure after
the work was done (eval's plot). Now each command asks `require()` first, and `cli.main` turns
any ModuleNotFoundError of a known optional module into the same one line, exit 2.

`COMMAND_EXTRAS` is also the README's "needs extra" column (tests/test_first_hour.py checks
that they agree).
"""

from __future__ import annotations

import importlib.util

from dlo_data.errors import MissingDependencyError

# top-level module -> (extra that installs it, pip package name)
MODULE_EXTRA: dict[str, tuple[str, str]] = {
    "newton": ("sim", "newton"),
    "warp": ("sim", "warp-lang"),
    "torch": ("torch", "torch"),
    "matplotlib": ("plot", "matplotlib"),
    "PIL": ("vision", "pillow"),
    "cv2": ("vision", "opencv-python-headless"),
    "skimage": ("vision", "scikit-image"),
    "scipy": ("vision", "scipy"),
    "datasets": ("hf", "datasets"),
    "huggingface_hub": ("hf", "huggingface-hub"),
    "yaml": ("hf", "pyyaml"),
    "ray": ("ray", "ray"),
    "fsspec": ("ray", "fsspec"),
    "h5py": ("ingest", "h5py"),
    "rosbags": ("ingest", "rosbags"),
    "av": ("video", "av"),
    "starlette": ("serve", "starlette"),
    "uvicorn": ("serve", "uvicorn"),
    "aiohttp": ("serve", "aiohttp"),
    "transformers": ("sam", "transformers"),
}

# command -> the extras it needs, as the README's column says it
COMMAND_EXTRAS: dict[str, str] = {
    "generate": "sim (+ ray with --ray)",
    "ingest": "tuples, states: none (HDF5 states: ingest); rgbd: vision; aloha-hdf5, rosbag: "
              "ingest; lerobot: none (vision for image features, + video for video ones); + ray "
              "with --ray",
    "validate": "none",
    "upgrade": "none",
    "info": "none",
    "stats": "none",
    "release": "plot (none with --no-figures; + hf with --push)",
    "verify": "none (sim with --resimulate)",
    "export": "none",
    "view": "plot",
    "plot": "plot",
    "serve": "serve",
    "train": "torch",
    "eval": "torch, plot",
}

# what an ingest format reads with (the readers import these lazily)
FORMAT_MODULES: dict[str, tuple[str, ...]] = {
    "rgbd": ("PIL", "cv2", "skimage", "scipy"),
    "aloha-hdf5": ("h5py",),
    "rosbag": ("rosbags",),
}


def install_hint(extras: list[str]) -> str:
    return "pip install -e \".[" + ",".join(dict.fromkeys(extras)) + "]\""


def missing_modules(*modules: str) -> list[str]:
    """The modules of `modules` that cannot be imported here (found without importing them)."""
    gone = []
    for m in modules:
        try:
            found = importlib.util.find_spec(m) is not None
        except (ImportError, ValueError):
            found = False
        if not found:
            gone.append(m)
    return gone


def require(command: str, *modules: str, why: str = "") -> None:
    """Refuse, in one line naming the extra, to run `command` without `modules`."""
    gone = missing_modules(*modules)
    if gone:
        raise MissingDependencyError(missing_text(command, gone, why))


def missing_text(command: str, modules: list[str], why: str = "") -> str:
    extras = [MODULE_EXTRA[m][0] for m in modules if m in MODULE_EXTRA]
    names = ", ".join(modules)
    verb = "is" if len(modules) == 1 else "are"
    fix = (f"install the {'/'.join(dict.fromkeys(extras))} extra: {install_hint(extras)}"
           if extras else f"pip install {' '.join(modules)}")
    return f"dlo-data {command}{why} needs {names}, which {verb} not installed; {fix}"


def from_import_error(command: str, exc: ImportError) -> MissingDependencyError | None:
    """The one-line error for an ImportError of a known optional module (None: not one)."""
    name = (getattr(exc, "name", None) or "").split(".")[0]
    if name not in MODULE_EXTRA:
        return None
    return MissingDependencyError(missing_text(command, [name]))
