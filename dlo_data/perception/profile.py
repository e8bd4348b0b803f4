"""Perception profiles: the TOML files in `perception/` that say how to see one rope.

A profile names the rope (length, radius, colour), the segmentation backend and its settings,
the centreline, lift and quality thresholds, and a camera preset used when a recording brings no
camera.json. Every key has a default, so a profile only states what differs; an unknown key is an
error (a typo must not silently fall back to a default).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dlo_data.errors import RecipeError

try:  # Python 3.11+
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

BACKENDS = ("classical", "sam2-transformers", "sam3-transformers", "sam2")
METHODS = ("lab_otsu", "hsv_range")


@dataclass(frozen=True)
class RopeSpec:
    """The rope: 70 points spanning `length_m` minus the two end caps of `radius_m`."""

    length_m: float = 0.70
    radius_m: float = 0.005
    n_points: int = 70
    # RGB if known: segmentation keeps only pixels nearer it than the table, and the colour filter
    # uses it instead of learning the colour from the frame; None ("auto") = learn it
    color: tuple[int, int, int] | None = None


@dataclass(frozen=True)
class SegmentationSpec:
    backend: str = "classical"
    method: str = "lab_otsu"
    hsv_lower: tuple[int, int, int] = (0, 0, 0)  # OpenCV HSV (H 0-179), method hsv_range
    hsv_upper: tuple[int, int, int] = (179, 255, 255)
    table_color: tuple[int, int, int] | None = None  # RGB; None = dominant colour of the frame
    rope_color_filter: bool = True  # drop foreground closer to a second colour than to the rope
    blur_px: float = 1.0
    open_px: int = 1
    close_px: int = 1
    min_height_m: float = -0.03  # valid depth outside [min, max] above the table is not rope
    max_height_m: float = 0.25
    # measured height under which a pixel is table surface (grain, stains), however it looks;
    # capped at half the rope's radius (the lowest a lying rope's visible surface gets is r)
    table_flat_m: float = 0.0025
    min_piece_m: float = 0.03  # components shorter than this are noise
    checkpoint: str = ""  # SAM backends: local checkpoint folder or file
    config: str = ""  # `sam2` package: model config name, e.g. configs/sam2.1/sam2.1_hiera_t.yaml
    prompt: str = "rope"  # SAM 3 text prompt
    device: str = "cpu"


@dataclass(frozen=True)
class CentrelineSpec:
    spur_factor: float = 2.0  # prune end branches shorter than this x rope width
    merge_factor: float = 3.0  # junctions joined by a branch shorter than this x width are one X
    smooth_px: float = 2.0  # Gaussian smoothing of the ordered pixel path
    max_combinations: int = 4096  # pairings tried by the global crossing rule
    max_junction_degree: int = 8  # above: clutter, only the greedy pairing is tried
    max_gap_factor: float = 12.0  # bridge gaps between pieces up to this x rope width


@dataclass(frozen=True)
class LiftSpec:
    flat_below_m: float = 0.003  # centre height above radius below which the rope lies flat
    lifted_above_m: float = 0.006  # ... and above which measured depth is used (blend between)
    depth_window_px: int = 1  # half-size of the window the depth median is taken over
    smooth_px: float = 6.0  # smoothing of measured depth along the chain


@dataclass(frozen=True)
class QualitySpec:
    length_warn: float = 0.05  # relative 3D length error
    length_fail: float = 0.20
    coverage_warn: float = 0.97
    coverage_fail: float = 0.85
    valid_depth_warn: float = 0.5
    flat_share_fail: float = 0.3  # chain points at table height (a stripe, a stain): fail above
    width_ratio_min: float = 0.5  # mask width along the chain / expected rope width: fail outside
    width_ratio_max: float = 1.8
    # crossings (issue 37): a frame whose crossings the depth contradicts (crossings.py), that
    # is not one chain through a junction, or whose length is this far off with a crossing
    # fails: a crossing read wrongly shifts every point after it along the rope
    crossing_check: bool = True
    crossing_length_fail: float = 0.02


@dataclass(frozen=True)
class BudgetSpec:
    """Bounded work per frame (issue 22): past `frame_s` a frame fails as 'time budget'."""

    frame_s: float = 0.8  # wall-clock seconds per frame; 0 = unbounded
    working_size_px: int = 1280  # larger images are downscaled to this long side first


@dataclass(frozen=True)
class PerceptionProfile:
    name: str = "default"
    description: str = ""
    camera_preset: str = "d435"
    rope: RopeSpec = field(default_factory=RopeSpec)
    segmentation: SegmentationSpec = field(default_factory=SegmentationSpec)
    centreline: CentrelineSpec = field(default_factory=CentrelineSpec)
    lift: LiftSpec = field(default_factory=LiftSpec)
    quality: QualitySpec = field(default_factory=QualitySpec)
    budget: BudgetSpec = field(default_factory=BudgetSpec)
    path: str = ""

    @classmethod
    def load(cls, name_or_path: str | Path = "default") -> PerceptionProfile:
        """A shipped profile by name (`perception/<name>.toml`) or a TOML file by path."""
        from dlo_data.resources import resource_dir, resource_file

        p = Path(name_or_path)
        if p.suffix != ".toml" or not p.exists():
            candidate = resource_file("perception", str(name_or_path))
            if candidate.exists():
                p = candidate
            elif not p.exists():
                shipped = sorted(f.stem for f in resource_dir("perception").glob("*.toml"))
                raise RecipeError(
                    f"perception profile not found; shipped profiles: {', '.join(shipped)}",
                    file=str(name_or_path),
                )
        try:
            data = tomllib.loads(p.read_text())
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
            raise RecipeError(f"perception profile is not valid TOML: {e}", file=str(p)) from None
        return cls.from_dict(data, file=str(p))

    @classmethod
    def from_dict(cls, data: dict[str, Any], *, file: str | None = None) -> PerceptionProfile:
        data = dict(data)
        sections = {"rope": RopeSpec, "segmentation": SegmentationSpec,
                    "centreline": CentrelineSpec, "lift": LiftSpec, "quality": QualitySpec,
                    "budget": BudgetSpec}
        kwargs: dict[str, Any] = {}
        top = data.pop("profile", {})
        for key, value in {**top, **{k: v for k, v in data.items() if k not in sections}}.items():
            if key == "camera":
                value = value.get("preset", "d435") if isinstance(value, dict) else value
                key = "camera_preset"
            if key not in ("name", "description", "camera_preset"):
                raise RecipeError(f"unknown perception profile key {key!r}", file=file)
            kwargs[key] = str(value)
        for section, klass in sections.items():
            kwargs[section] = _build(klass, data.get(section, {}), section, file)
        seg = kwargs["segmentation"]
        if seg.backend not in BACKENDS:
            raise RecipeError(
                f"segmentation backend {seg.backend!r} unknown; expected one of {BACKENDS}",
                file=file,
            )
        if seg.method not in METHODS:
            raise RecipeError(
                f"segmentation method {seg.method!r} unknown; expected one of {METHODS}", file=file
            )
        colour = kwargs["rope"].color
        if colour is not None and not (isinstance(colour, tuple) and len(colour) == 3 and all(
                isinstance(c, int) and 0 <= c <= 255 for c in colour)):
            raise RecipeError(f"rope.color must be \"auto\" or [R, G, B] in 0-255, got "
                              f"{colour!r}", file=file)
        if kwargs["rope"].n_points < 2 or kwargs["rope"].length_m < 0:
            raise RecipeError("rope needs n_points >= 2 and length_m >= 0", file=file)
        return cls(**kwargs, path=str(file or ""))


def _build(klass: type, values: dict[str, Any], section: str, file: str | None) -> Any:
    names = {f.name: f for f in dataclasses.fields(klass)}
    out: dict[str, Any] = {}
    for key, value in values.items():
        if key not in names:
            raise RecipeError(
                f"unknown key {key!r} in [{section}]; expected one of {sorted(names)}", file=file
            )
        default = getattr(klass(), key)
        if isinstance(value, list):
            value = tuple(value)
        elif isinstance(default, bool):
            value = bool(value)
        elif isinstance(default, float):
            value = float(value)
        elif isinstance(default, int):
            value = int(value)
        out[key] = None if value == "auto" else value
    return klass(**out)
