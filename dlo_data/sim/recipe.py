"""Generation recipes: the TOML files under `generators/` parsed into typed, frozen settings.

A recipe fixes one physics configuration, the action law and the episode shape; together with a
seed it determines every initial shape and action of a dataset (docs/findings.md, 'Determinism').
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10, which requires-python allows
    import tomli as tomllib  # type: ignore[no-redef]

from dlo_data.actions import ActionLaw, ShapeLaw
from dlo_data.errors import RecipeError
from dlo_data.records import ActionRules
from dlo_data.resources import resource_dir

BEND_CONVENTIONS = ("rigidity_EI", "per_joint")


@dataclass(frozen=True)
class RopeSpec:
    """The rope of Table I and how it maps onto Newton's rod joints and capsule shapes."""

    segments: int = 70
    segment_length: float = 0.01
    radius: float = 0.005
    density: float = 1000.0
    stiffness: float = 0.005
    bend_stiffness_convention: str = "rigidity_EI"
    bend_damping: float = 1.0e-2
    stretch_stiffness: float = 1.0e5
    stretch_damping: float = 0.0
    friction: float = 0.8
    contact_ke: float = 1.0e4
    contact_kd: float = 0.0
    contact_gap: float = 0.005

    @property
    def bend_stiffness_per_joint(self) -> float:
        """Newton 1.8's `bend_stiffness` [N m/rad]: EI / L for a rigidity, else used as given."""
        if self.bend_stiffness_convention == "rigidity_EI":
            return self.stiffness / self.segment_length
        return self.stiffness


SOLVER_PATHS = ("newton", "fused")


def recipe_sha256(recipe: dict[str, Any]) -> str:
    """Hash of a recipe's values as `Recipe.to_dict()` gives them (canonical JSON), leaving out
    the file it was read from: a manifest's recorded recipe and a recipe file compare by it."""
    import hashlib
    import json

    d = {k: v for k, v in recipe.items() if k != "source_path"}
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()


@dataclass(frozen=True)
class SolverSpec:
    """Time stepping of Newton's VBD solver."""

    fps: float = 60.0
    substeps: int = 10
    iterations: int = 10
    broad_phase: str = "sap"  # newton.CollisionPipeline broad_phase: explicit | nxn | sap
    collide_every: int = 1  # substeps between collision detections
    contact_matching: str = "sticky"  # CollisionPipeline: sticky | latest | disabled
    contacts_per_world: int = 512  # rigid contact slots per rope (Newton's estimate: ~3,850)
    # How the VBD iterations are scheduled: "newton" (SolverVBD's per-colour launches) or "fused"
    # (dlo_data/sim/fused.py: one block per world, the same Newton functions, one launch per
    # substep). Rounding-level differences only; the manifest records which one made a dataset.
    path: str = "newton"

    @property
    def frame_dt(self) -> float:
        return 1.0 / self.fps


@dataclass(frozen=True)
class GraspSpec:
    """The kinematic pick-lift-move-lower-release of one gripper (paper Sec. III)."""

    lift_height: float = 0.02
    lift_time: float = 0.25
    move_time: float = 0.4
    lower_time: float = 0.25
    hold_time: float = 0.1


@dataclass(frozen=True)
class SettleSpec:
    """When a rope counts as at rest: max segment motion over a window, several in a row."""

    window_frames: int = 6
    motion_threshold: float = 5.0e-5
    quiet_windows: int = 2
    max_frames: int = 600


@dataclass(frozen=True)
class HealthSpec:
    """Limits beyond which a world is discarded and its episode regenerated."""

    max_spacing_ratio: float = 1.25
    min_z: float = -0.002
    max_radius: float = 2.0
    max_step: float = 0.05
    max_regenerations: int = 5


@dataclass(frozen=True)
class Recipe:
    """One generation recipe: name, episode shape and all the physics settings."""

    name: str
    episodes: int
    transitions: int
    seed: int
    rope: RopeSpec
    solver: SolverSpec
    grasp: GraspSpec
    settle: SettleSpec
    shape: ShapeLaw  # [initial_shape]: the sampler's own type, as [actions] is ActionLaw
    actions: ActionLaw
    health: HealthSpec
    source_path: str = ""
    description: str = ""

    @property
    def manip_frames(self) -> int:
        g = self.grasp
        total = g.lift_time + g.move_time + g.lower_time + g.hold_time
        return max(1, round(total * self.solver.fps))

    def rules(self) -> ActionRules:
        """The bounds the writer and `dlo-data validate` hold this recipe's episodes to."""
        return ActionRules(
            n_segments=self.rope.segments,
            delta_min=self.actions.delta_min,
            delta_max=self.actions.delta_max,
            min_bimanual_gap=self.actions.min_bimanual_gap,
            segment_length=self.rope.segment_length,
        )

    def to_dict(self) -> dict[str, Any]:
        """Every value of the recipe, path-free (a manifest must not carry the producer's
        folders): the file it was read from is named by its base name only."""
        d = asdict(self)
        d["source_path"] = Path(self.source_path).name if self.source_path else ""
        d["rope"]["bend_stiffness_per_joint"] = self.rope.bend_stiffness_per_joint
        return d

    def sha256(self) -> str:
        """A content hash of `to_dict()`: same physics, same hash (see `recipe_sha256`)."""
        return recipe_sha256(self.to_dict())


_SECTIONS = {
    "rope": RopeSpec,
    "solver": SolverSpec,
    "grasp": GraspSpec,
    "settle": SettleSpec,
    "initial_shape": ShapeLaw,
    "actions": ActionLaw,
    "health": HealthSpec,
}


def _section(doc: dict[str, Any], key: str, cls: type, path: str) -> Any:
    raw = doc.get(key, {})
    if not isinstance(raw, dict):
        raise RecipeError(f"[{key}] must be a table", file=path)
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(raw) - set(known))
    if unknown:
        raise RecipeError(f"[{key}] has unknown keys {unknown}; known: {sorted(known)}", file=path)
    values = {}
    for name, value in raw.items():
        default = getattr(cls(), name)
        if isinstance(default, bool) or not isinstance(default, (int, float)):
            values[name] = value
        elif isinstance(default, int) and not isinstance(value, int):
            raise RecipeError(f"[{key}] {name} must be an integer, got {value!r}", file=path)
        elif not isinstance(value, (int, float)) or isinstance(value, bool):
            raise RecipeError(f"[{key}] {name} must be a number, got {value!r}", file=path)
        else:
            values[name] = type(default)(value)
    return cls(**values)


def _check(recipe: Recipe, path: str) -> None:
    def fail(msg: str) -> None:
        raise RecipeError(msg, file=path)

    r, a, s = recipe.rope, recipe.actions, recipe.solver
    if r.bend_stiffness_convention not in BEND_CONVENTIONS:
        fail(f"[rope] bend_stiffness_convention must be one of {BEND_CONVENTIONS}")
    if r.segments < 2 or r.segment_length <= 0 or r.radius <= 0:
        fail("[rope] needs segments >= 2 and positive segment_length and radius")
    if abs(a.p_left + a.p_right + a.p_both - 1.0) > 1e-9 or min(a.p_left, a.p_right, a.p_both) < 0:
        fail("[actions] p_left + p_right + p_both must be 1 and each >= 0")
    if not 0 <= a.delta_min <= a.delta_max:
        fail("[actions] needs 0 <= delta_min <= delta_max")
    if a.p_both > 0 and a.min_bimanual_gap >= r.segments:
        fail("[actions] min_bimanual_gap leaves no room for bimanual grasps")
    if s.substeps < 2 or s.substeps % 2:
        fail("[solver] substeps must be even (the state ping-pong returns to state 0 each frame)")
    if s.broad_phase not in ("explicit", "nxn", "sap"):
        fail("[solver] broad_phase must be explicit, nxn or sap")
    if s.contact_matching not in ("disabled", "latest", "sticky"):
        fail("[solver] contact_matching must be disabled, latest or sticky")
    if s.collide_every < 1 or s.substeps % s.collide_every:
        fail("[solver] collide_every must divide substeps")
    if s.path not in SOLVER_PATHS:
        fail(f"[solver] path must be one of {', '.join(SOLVER_PATHS)}")
    if recipe.transitions < 1 or recipe.episodes < 1:
        fail("[recipe] episodes and transitions must be >= 1")
    if recipe.settle.window_frames < 1 or recipe.settle.quiet_windows < 1:
        fail("[settle] window_frames and quiet_windows must be >= 1")


def load_recipe(name_or_path: str) -> Recipe:
    """A recipe by shipped name (`forwarddlo`, `quick`) or by path to a TOML file."""
    candidate = Path(name_or_path)
    if candidate.suffix == ".toml" or candidate.exists():
        path = candidate
    else:
        path = resource_dir("generators") / f"{name_or_path}.toml"
        if not path.exists():
            shipped = sorted(p.stem for p in resource_dir("generators").glob("*.toml"))
            raise RecipeError(
                f"no recipe named {name_or_path!r}; shipped recipes: {shipped} "
                "(or pass a path to a .toml file)",
                file=str(path),
            )
    if not path.exists():
        raise RecipeError("recipe file not found", file=str(path))
    try:
        doc = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise RecipeError(f"not valid TOML: {exc}", file=str(path)) from exc
    head = doc.get("recipe", {})
    spath = str(path)
    unknown = sorted(set(doc) - set(_SECTIONS) - {"recipe"})
    if unknown:
        raise RecipeError(f"unknown tables {unknown}", file=spath)
    return _built(head, doc, spath, default_name=path.stem, source_path=spath)


def _built(head: dict[str, Any], sections: dict[str, Any], where: str, *, default_name: str,
           source_path: str, what: str = "recipe") -> Recipe:
    """A checked Recipe from its [recipe] head and its section tables (a TOML file's, or what a
    manifest recorded): the one place both ways construct it."""
    try:
        recipe = Recipe(
            name=str(head.get("name", default_name)),
            episodes=int(head.get("episodes", 1)),
            transitions=int(head.get("transitions", 56)),
            seed=int(head.get("seed", 0)),
            description=str(head.get("description", "")),
            rope=_section(sections, "rope", RopeSpec, where),
            solver=_section(sections, "solver", SolverSpec, where),
            grasp=_section(sections, "grasp", GraspSpec, where),
            settle=_section(sections, "settle", SettleSpec, where),
            shape=_section(sections, "initial_shape", ShapeLaw, where),
            actions=_section(sections, "actions", ActionLaw, where),
            health=_section(sections, "health", HealthSpec, where),
            source_path=source_path,
        )
    except (TypeError, ValueError) as exc:
        raise RecipeError(f"malformed {what}: {exc}", file=where) from exc
    _check(recipe, where)
    return recipe


_FIELD_OF_SECTION = {"initial_shape": "shape"}


def recipe_from_dict(doc: dict[str, Any], where: str) -> Recipe:
    """The recipe a manifest recorded (`Recipe.to_dict()`), checked like a recipe file.

    `dlo-data verify --resimulate` rebuilds the physics from this alone, so an unknown key is
    refused rather than dropped: a setting this version cannot honour would make a different rope.
    A section missing from an older manifest takes the defaults those versions used.
    """
    if not isinstance(doc, dict) or not doc:
        raise RecipeError("the manifest records no recipe", file=where)
    sections = {}
    for section in _SECTIONS:
        raw = dict(doc.get(_FIELD_OF_SECTION.get(section, section)) or {})
        raw.pop("bend_stiffness_per_joint", None)  # derived (RopeSpec property), not a setting
        sections[section] = raw
    head = {"name", "episodes", "transitions", "seed", "source_path", "description"}
    unknown = sorted(set(doc) - head - {_FIELD_OF_SECTION.get(s, s) for s in _SECTIONS})
    if unknown:
        raise RecipeError(f"recorded recipe has unknown parts {unknown}", file=where)
    return _built(doc, sections, where, default_name="",
                  source_path=str(doc.get("source_path", "")), what="recorded recipe")


def with_overrides(recipe: Recipe, settings: list[str]) -> Recipe:
    """`recipe` with SECTION.KEY=VALUE overrides (TOML scalars), checked like a recipe file.

    Benchmarks and sweeps vary one setting without writing a TOML file; the same checks as
    `load_recipe` apply, so an override can never produce a recipe a file could not.
    """
    where = f"{recipe.source_path or recipe.name} with overrides {settings}"
    for item in settings:
        key, sep, value = item.partition("=")
        section, dot, name = key.strip().partition(".")
        if not sep or not dot or section not in _SECTIONS:
            raise RecipeError(
                f"override {item!r} must read SECTION.KEY=VALUE with SECTION one of "
                f"{sorted(_SECTIONS)}", file=where)
        try:
            parsed = tomllib.loads(f"v = {value.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            parsed = value.strip()  # a bare word such as sap
        attr = _FIELD_OF_SECTION.get(section, section)
        doc = {section: {**asdict(getattr(recipe, attr)), name.strip(): parsed}}
        recipe = replace(recipe, **{attr: _section(doc, section, _SECTIONS[section], where)})
    _check(recipe, where)
    return recipe
