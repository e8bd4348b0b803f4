"""`dlo-data verify --resimulate K`: re-run stored episodes from the manifest's recipe and seeds.

A generated dataset records everything that determines an episode: the recipe (every physics
setting, `source.recipe`), the run seed, and per episode the attempt whose sub-seed produced it
(`episode_meta`). Re-simulating K random episodes and comparing them with the stored states lets
anyone check that a published dataset is what its recipe makes, without trusting its producer.

What "the same" means: the initial shape and the actions come from seeded generators and must be
equal exactly. The states come from floating-point physics: on the device and solver path that made
them they agree to float round-off (batching worlds differently changes summation order in the
contact kernels, and round-off grows over a few hundred substeps; the resume test measured well
under 1 mm), on another device they agree only to the solver's tolerance. So the report gives the
largest difference per episode, says whether it is bit-identical, and passes when it is within
`tolerance_m` (1 mm by default, a tenth of a segment).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dlo_data.errors import DloDataError

DEFAULT_TOLERANCE_M = 1e-3


@dataclass
class ResimulatedEpisode:
    """One stored episode against its re-simulation."""

    episode: int
    original_episode: int
    attempt: int
    transitions: int
    max_abs_diff_m: float
    actions_equal: bool
    problem: str = ""

    @property
    def identical(self) -> bool:
        return self.actions_equal and not self.problem and self.max_abs_diff_m == 0.0

    def ok(self, tolerance_m: float) -> bool:
        return self.actions_equal and not self.problem and self.max_abs_diff_m <= tolerance_m


@dataclass
class ResimulationReport:
    path: str
    device: str
    recorded_device: str
    solver_path: str
    tolerance_m: float
    episodes: list[ResimulatedEpisode] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return bool(self.episodes) and all(e.ok(self.tolerance_m) for e in self.episodes)

    @property
    def same_device(self) -> bool:
        return self.device == self.recorded_device

    def to_dict(self) -> dict[str, Any]:
        return {
            "path": self.path, "device": self.device, "recorded_device": self.recorded_device,
            "solver_path": self.solver_path, "tolerance_m": self.tolerance_m, "ok": self.ok,
            "seconds": round(self.seconds, 2),
            "episodes": [{**e.__dict__, "identical": e.identical} for e in self.episodes],
        }


@dataclass
class _Origin:
    """Where a stored episode came from: recipe, run seed, original id and attempt."""

    recipe: dict[str, Any]
    recipe_sha256: str | None
    seed: int
    original: int
    attempt: int
    device: str


def _sim_inputs(manifest: Any) -> list[dict[str, Any]]:
    """The generation runs behind a dataset: itself, or a release's sim inputs."""
    from dlo_data.store.provenance import ReleaseSource

    src = manifest.provenance
    if src.kind == "sim":
        return [{**src.raw, "device": manifest.producer_info.device or ""}]
    if isinstance(src, ReleaseSource):
        inputs = src.release.inputs if src.release else []
        return [{**i, "device": (i.get("producer") or {}).get("device", "")}
                for i in inputs if i.get("kind") == "sim"]
    return []


def _origin(manifest: Any, episode: int, recipe_id: str, path: Path) -> _Origin:
    meta = manifest.episode_meta.get(str(episode)) or {}
    sub = meta.get("sub_seed") or []
    if "seed" not in meta or len(sub) < 2:
        raise DloDataError(f"episode {episode} records no seed and sub-seed; it cannot be "
                           "re-simulated", file=str(path / "manifest.json"))
    seed, original = int(meta["seed"]), int(sub[1])
    runs = [i for i in _sim_inputs(manifest)
            if (i.get("recipe") or {}).get("name", i.get("recipe_name")) == recipe_id
            and int(i.get("seed", -1)) == seed]
    if not runs:
        raise DloDataError(f"episode {episode}: no generation run with recipe {recipe_id!r} and "
                           f"seed {seed} in the manifest", file=str(path / "manifest.json"))
    run = runs[0]
    return _Origin(run.get("recipe") or {}, run.get("recipe_sha256"), seed, original,
                   int(meta.get("attempt", 0)), str(run.get("device", "")))


def pick_episodes(episode_ids: np.ndarray, k: int, pick_seed: int) -> list[int]:
    """K distinct episode ids drawn at random (seeded, so a report can be repeated)."""
    if k < 1:
        raise DloDataError("--resimulate must be >= 1")
    rng = np.random.default_rng(pick_seed)
    ids = np.asarray(episode_ids)
    chosen = rng.choice(ids, size=min(k, ids.size), replace=False)
    return sorted(int(e) for e in chosen)


def resimulate(
    path: Path,
    k: int,
    *,
    device: str = "cpu",
    worlds: int | None = None,
    pick_seed: int = 0,
    tolerance_m: float = DEFAULT_TOLERANCE_M,
    progress: bool = False,
) -> ResimulationReport:
    """Re-run K random stored episodes of a generated dataset or release and compare them."""
    import time

    from dlo_data.opener import open_dataset
    from dlo_data.sim.generate import _require_sim, check_device_arguments, warp_setup
    from dlo_data.sim.recipe import recipe_from_dict, recipe_sha256

    path = Path(path)
    ds = open_dataset(path)
    m = ds.manifest
    if not _sim_inputs(m):
        raise DloDataError("--resimulate needs a generated dataset (or a release of one); this "
                           f"one's source is {m.provenance.kind!r}", file=str(path))
    sim_ids = [int(e) for e, src in zip(m.episodes.id, m.episodes.source) if src == "sim"]
    chosen = pick_episodes(np.asarray(sim_ids), k, pick_seed)
    check_device_arguments(device, worlds)
    pos = {int(e): i for i, e in enumerate(m.episodes.id)}
    origins = {e: _origin(m, e, m.episodes.recipe_id[pos[e]], path) for e in chosen}
    _require_sim()
    warp_setup()
    from dlo_data.sim.driver import make_runner, run_episodes

    t0 = time.perf_counter()
    first = origins[chosen[0]]
    report = ResimulationReport(str(path), device, first.device, "", tolerance_m)
    groups: dict[tuple[str, int], list[int]] = {}
    for e, o in origins.items():
        groups.setdefault((recipe_sha256(o.recipe), o.seed), []).append(e)
    for (_, seed), members in groups.items():
        o = origins[members[0]]
        recipe = recipe_from_dict(o.recipe, str(path / "manifest.json"))
        if o.recipe_sha256 and recipe.sha256() != o.recipe_sha256:
            raise DloDataError("the recorded recipe does not hash to the recorded recipe_sha256; "
                               "the manifest was edited", file=str(path / "manifest.json"))
        report.solver_path = recipe.solver.path
        by_original = {origins[e].original: e for e in members}
        runner = make_runner(recipe, worlds or len(members), device, episodes=len(members))
        attempts = {origins[e].original: origins[e].attempt for e in members}
        for rec in run_episodes(recipe, seed, sorted(by_original), runner, check=False,
                                first_attempt=attempts):
            stored_id = by_original[rec.episode_id]
            report.episodes.append(_compare(ds.episode(stored_id), rec, stored_id,
                                            attempts[rec.episode_id]))
            if progress:
                e = report.episodes[-1]
                print(f"  episode {stored_id}: max |diff| {e.max_abs_diff_m * 1e3:.4f} mm"
                      f"{' (bit-identical)' if e.identical else ''}", flush=True)
    report.episodes.sort(key=lambda e: e.episode)
    report.seconds = time.perf_counter() - t0
    return report


def _compare(stored: Any, rec: Any, stored_id: int, attempt: int) -> ResimulatedEpisode:
    problem = ""
    got_attempt = int(rec.meta.get("attempt", 0))
    if got_attempt != attempt:
        problem = (f"failed in re-simulation at attempt {attempt} (the stored episode came from "
                   f"it); the run went on to attempt {got_attempt}")
    a, b = np.asarray(stored.states), np.asarray(rec.states, dtype=np.float32)
    if a.shape != b.shape:
        return ResimulatedEpisode(stored_id, rec.episode_id, attempt, len(a) - 1, float("inf"),
                                  False, problem or f"shape {a.shape} stored, {b.shape} now")
    equal = all(np.array_equal(np.asarray(getattr(stored, f)), np.asarray(getattr(rec, f)))
                for f in ("active", "index", "delta"))
    diff = float(np.abs(a.astype(np.float64) - b).max()) if a.size else 0.0
    return ResimulatedEpisode(stored_id, rec.episode_id, attempt, len(a) - 1, diff, equal,
                              problem)
