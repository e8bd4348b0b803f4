"""`dlo-data release`: combine dataset folders (sim and real) into one publishable release.

The release is built in a temporary sibling folder and renamed into place at the end, so an
interrupted run never leaves a half release under the final name. Episodes get new ids (unique
across inputs; the origin of each is recorded), are split by `splits.plan_splits` and rewritten
as per-config, per-split shards; the manifest, stats, figures, card and checksums follow.
"""

from __future__ import annotations

import datetime as _dt
import json
import shutil
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dlo_data import __version__
from dlo_data.errors import DloDataError
from dlo_data.jobs import ordered_map, resolve_jobs
from dlo_data.opener import open_dataset
from dlo_data.records import ActionRules
from dlo_data.release import layout as L
from dlo_data.release.card import write_card
from dlo_data.release.checksums import write_checksums
from dlo_data.release.shards import InputShard
from dlo_data.release.splits import SPLITS, SplitItem, SplitPlan, plan_splits, split_warnings
from dlo_data.resources import resource_dir
from dlo_data.schema import current_schema
from dlo_data.stats import StatsAccumulator
from dlo_data.store.atomic import sha256_file, work_dir_for, write_bytes_atomic
from dlo_data.store.layout import MANIFEST, TMP_PREFIX
from dlo_data.store.manifest import EpisodeIndex, Manifest, ShardEntry, is_release_folder
from dlo_data.store.mcap_shard import EPISODE_GAP_S
from dlo_data.store.oserrors import one_line_os_errors
from dlo_data.store.provenance import ReleaseSource
from dlo_data.store.publish import claim_output, publish_folder
from dlo_data.store.reader import Dataset
from dlo_data.store.shard_sink import BYTES_PER_ROW, DEFAULT_SHARD_BYTES


@dataclass
class ReleaseOptions:
    """What a release is called and how it is cut; every field lands in the manifest or card."""

    name: str = "dlo-rope-dynamics"
    version: str = "1.0.0"
    pretty_name: str | None = None
    license: str = "cc-by-4.0"
    test_share: float = 0.10
    val_share: float = 0.05
    seed: int = 0
    group_real_by: str = "run"  # "run": a run / recording stays whole; "episode": no grouping
    mcap: bool = True
    figures: bool = True
    target_shard_bytes: int = DEFAULT_SHARD_BYTES
    overwrite: bool = False
    verify: bool = True  # run `verify` on the built folder before it gets its final name
    jobs: int = 0  # processes writing (and verifying) shards; 0: one per CPU (dlo_data.jobs)
    repo_id: str | None = None  # the Hub repo the card's snippets name (set by --push)


@dataclass
class _Input:
    name: str
    path: Path
    ds: Dataset
    manifest_sha256: str


@dataclass
class _Ep:
    """One episode of one input on its way into the release."""

    input: int
    pos: int  # position in the input's episode index
    orig_id: int
    new_id: int
    source: str
    rope_id: str
    recipe_id: str
    rows: int
    group: str
    split: str = "train"


@dataclass
class _Bucket:
    config: str
    split: str
    shards: list[list[_Ep]] = field(default_factory=list)


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def _open_inputs(sources: Sequence[Path]) -> list[_Input]:
    if not sources:
        raise DloDataError("give at least one dataset folder to release")
    inputs, names = [], set()
    for src in sources:
        src = Path(src)
        ds = open_dataset(src)  # sizes and footers here; every file is hashed in parallel
        # before any of its rows is used (`shards.split_input_shard`): a release seals data
        if isinstance(ds.manifest.provenance, ReleaseSource):
            raise DloDataError("is already a release; give the dataset folders it was made from",
                               file=str(src))
        name = src.resolve().name or "dataset"
        base, k = name, 2
        while name in names:
            name, k = f"{base}-{k}", k + 1
        names.add(name)
        inputs.append(_Input(name, src, ds, sha256_file(src / MANIFEST)))
    return inputs


def _group(inp: _Input, pos: int, source: str, orig: int, group_real_by: str) -> str:
    m = inp.ds.manifest
    if source != "real" or group_real_by == "episode":
        return f"{inp.name}:episode:{orig}"
    meta = m.episode_meta.get(str(orig), {})
    run = meta.get("run_id") or meta.get("run") or m.episodes.recipe_id[pos] or f"episode:{orig}"
    return f"{inp.name}:run:{run}"


def _collect(inputs: list[_Input], opts: ReleaseOptions) -> list[_Ep]:
    eps: list[_Ep] = []
    for k, inp in enumerate(inputs):
        idx = inp.ds.manifest.episodes
        for pos, orig in enumerate(idx.id):
            source = idx.source[pos]
            if source not in L.CONFIGS:
                raise DloDataError(f"source {source!r} is neither 'sim' nor 'real'",
                                   file=str(inp.path / MANIFEST), episode=orig)
            eps.append(_Ep(k, pos, int(orig), -1, source, idx.rope_id[pos], idx.recipe_id[pos],
                           int(idx.rows[pos]),
                           _group(inp, pos, source, int(orig), opts.group_real_by)))
    eps.sort(key=lambda e: (L.CONFIGS.index(e.source), e.input, e.orig_id))
    for new_id, e in enumerate(eps):
        e.new_id = new_id
    return eps


def _merged_rules(inputs: list[_Input]) -> ActionRules:
    """The loosest bounds of all inputs: every released episode passes `dlo-data validate`.

    Rules belong to each input (its rope, its source): the manifest's one `rules` block is their
    hull, so a release of a 10 mm sim rope and a 15 mm real rope gets the spacing band that
    holds both (segment length at the band's centre, tolerance its half-width). Each input's
    own rules stay in `source.release.provenance.inputs[].rules` and `dlo-data verify` checks
    every episode against the rules of the input it came from (`origin.input`).
    """
    rules = [ActionRules.from_dict(i.ds.manifest.rules) for i in inputs]
    r0 = rules[0]
    lo = min(r.segment_length * (1 - r.spacing_tolerance) for r in rules)
    hi = max(r.segment_length * (1 + r.spacing_tolerance) for r in rules)
    same = all(r.segment_length == r0.segment_length for r in rules)
    return ActionRules(
        n_segments=r0.n_segments,
        delta_min=min(r.delta_min for r in rules),
        delta_max=max(r.delta_max for r in rules),
        min_bimanual_gap=min(r.min_bimanual_gap for r in rules),
        segment_length=r0.segment_length if same else (lo + hi) / 2,
        spacing_tolerance=(max(r.spacing_tolerance for r in rules) if same
                           else (hi - lo) / (hi + lo)),
        table_z_min=min(r.table_z_min for r in rules),
        workspace_radius=max(r.workspace_radius for r in rules),
        delta_slack=max(r.delta_slack for r in rules),
    )


def _buckets(eps: list[_Ep], target_bytes: int) -> list[_Bucket]:
    out = []
    for config in L.CONFIGS:
        for split in SPLITS:
            members = [e for e in eps if e.source == config and e.split == split]
            if not members:
                continue
            b = _Bucket(config, split, [[]])
            rows = 0
            for e in members:
                if b.shards[-1] and (rows + e.rows) * BYTES_PER_ROW > target_bytes:
                    b.shards.append([])
                    rows = 0
                b.shards[-1].append(e)
                rows += e.rows
            out.append(b)
    return out


def _input_shards(inputs: list[_Input]) -> list[list[InputShard]]:
    """Each input's shards as the workers get them (absolute paths, recorded digests)."""
    out = []
    for inp in inputs:
        out.append([InputShard(
            str(inp.path / s.parquet.path), s.parquet.sha256, s.footer_crc32,
            str(inp.path / s.mcap.path) if s.mcap is not None else None,
            s.mcap.sha256 if s.mcap is not None else None) for s in inp.ds.manifest.shards])
    return out


def _write_shards(
    root: Path, inputs: list[_Input], buckets: list[_Bucket], opts: ReleaseOptions,
    index: EpisodeIndex, stats: dict[tuple[str, str], StatsAccumulator], meta: dict[str, Any],
) -> tuple[list[ShardEntry], dict[str, dict[str, dict[str, Any]]]]:
    """Every release shard, `opts.jobs` processes at a time (`release.shards`): input shards
    split into per-release-shard parts, then release shards written from their parts. Results
    are taken in order, so the manifest, the statistics and every byte written are the same
    for any number of jobs."""
    from dlo_data.release.shards import ShardTask, split_input_shard, write_release_shard

    jobs = resolve_jobs(opts.jobs)
    files = _input_shards(inputs)
    shard_pos = [{s.id: k for k, s in enumerate(i.ds.manifest.shards)} for i in inputs]
    where: list[tuple[_Bucket, int]] = [(b, i) for b in buckets for i in range(len(b.shards))]
    # 1. every input shard: hashed, decoded once, its episodes sent to their release shards
    wanted: dict[tuple[int, int], list[tuple[_Ep, int]]] = {}  # input shard -> (episode, dest)
    for sid, (b, i) in enumerate(where):
        for e in b.shards[i]:
            k = shard_pos[e.input][inputs[e.input].ds.manifest.episodes.shard[e.pos]]
            wanted.setdefault((e.input, k), []).append((e, sid))
    keys = [(i, k) for i in range(len(inputs)) for k in range(len(files[i]))]
    parts_dir = root / f"{TMP_PREFIX}parts"
    parts_dir.mkdir()
    try:
        calls = []
        for tag, (i, k) in enumerate(keys):
            got = wanted.get((i, k), [])
            idx = inputs[i].ds.manifest.episodes
            calls.append((files[i][k],
                          np.asarray([idx.row[e.pos] for e, _ in got], dtype=np.int64),
                          np.asarray([e.rows for e, _ in got], dtype=np.int64),
                          np.asarray([e.orig_id for e, _ in got], dtype=np.int64),
                          np.asarray([d for _, d in got], dtype=np.int64), str(parts_dir), tag))
        splits = ordered_map(split_input_shard, calls, jobs)
        placed: dict[tuple[int, int], tuple[float, tuple[int, int], int]] = {}
        for tag, ((i, k), sp) in enumerate(zip(keys, splits)):
            for j, (e, _d) in enumerate(wanted.get((i, k), [])):
                placed[(e.input, e.pos)] = (float(sp.durations[j]), (tag, _d),
                                            int(sp.offsets[j]))
        # 2. every release shard, from its parts
        tasks: list[ShardTask] = []
        clock_s = 0.0  # one MCAP timeline over the whole release, in file order
        for sid, (b, i) in enumerate(where):
            members = b.shards[i]
            n = len(b.shards)
            part_ix: dict[int, int] = {}  # input tag -> index in this task's parts
            part, offset, starts = [], [], []
            for e in members:
                sec, (tag, _d), off = placed[(e.input, e.pos)]
                part.append(part_ix.setdefault(tag, len(part_ix)))
                offset.append(off)
                starts.append(clock_s)  # as store.mcap_shard.packed_starts lays them out
                clock_s += sec + EPISODE_GAP_S
            tasks.append(ShardTask(
                root=str(root), shard_id=sid, parquet_path=L.parquet_path(b.config, b.split, i, n),
                mcap_path=L.mcap_path(b.config, b.split, i, n) if opts.mcap else None,
                metadata={"dlo_data.shard_id": str(sid),
                          "dlo_data.release": f"{opts.name} {opts.version}",
                          "dlo_data.config": b.config, "dlo_data.split": b.split},
                parts=[splits[tag].parts[sid] for tag in part_ix],
                part=np.asarray(part, dtype=np.int64), offset=np.asarray(offset, dtype=np.int64),
                rows=np.asarray([e.rows for e in members], dtype=np.int64),
                orig_id=np.asarray([e.orig_id for e in members], dtype=np.int64),
                new_id=np.asarray([e.new_id for e in members], dtype=np.int64),
                mcap_start_s=np.asarray(starts, dtype=np.float64)))
        done = ordered_map(write_release_shard, [(t,) for t in tasks], jobs)
    except BaseException:
        shutil.rmtree(parts_dir, ignore_errors=True)  # the first error is the one to report
        raise
    shutil.rmtree(parts_dir)  # a part that cannot be removed is a storage error, not a stray
    # file for verify to find
    shards: list[ShardEntry] = []
    summary: dict[str, dict[str, dict[str, Any]]] = {}
    for (b, i), task, res in zip(where, tasks, done):
        info = summary.setdefault(b.config, {}).setdefault(b.split, {
            "episodes": 0, "transitions": 0, "rows": 0, "num_bytes": 0, "parquet_bytes": 0,
            "files": [], "episode_ids": []})
        entry = res.entry
        shards.append(entry)
        stats.setdefault((b.config, b.split), StatsAccumulator()).merge(res.stats)
        row = 0
        for e in b.shards[i]:
            index.append(e.new_id, entry.id, row, e.rows, e.source, e.rope_id, e.recipe_id)
            row += e.rows
            ep_meta = inputs[e.input].ds.manifest.episode_meta.get(str(e.orig_id))
            if ep_meta:
                meta[str(e.new_id)] = ep_meta
        info["episodes"] += entry.episodes
        info["transitions"] += entry.transitions
        info["rows"] += entry.rows
        info["num_bytes"] += res.num_bytes
        info["parquet_bytes"] += entry.parquet.bytes
        info["files"].append(task.parquet_path)
        info["episode_ids"] += [e.new_id for e in b.shards[i]]
    return shards, summary


def _shipped_recipe_if_same(name: str, source: dict[str, Any]) -> Path | None:
    """The shipped recipe file of that name when it is the recipe the manifest recorded.

    Only the shipped file is read, never a path a manifest names: a manifest made elsewhere
    carries no paths of its producer's machine, and a copied file must be the one used.
    """
    path = resource_dir("generators") / f"{name}.toml"
    if not path.is_file():
        return None
    from dlo_data.sim.recipe import load_recipe, recipe_sha256

    try:
        shipped = load_recipe(str(path)).sha256()
    except DloDataError:
        return None
    return path if recipe_sha256(source.get("recipe") or {}) == shipped else None


def _copy_recipes_and_profiles(root: Path, inputs: list[_Input]) -> dict[str, list[str]]:
    """The generation recipes and perception profiles the inputs name, copied in as used."""
    copied: dict[str, list[str]] = {"recipes": [], "profiles": []}
    for inp in inputs:
        src = inp.ds.manifest.source
        name = src.get("recipe_name") or (src.get("recipe") or {}).get("name")
        if name:
            dest = root / L.RECIPES_DIR / f"{name}.toml"
            found = _shipped_recipe_if_same(name, src)
            if found is not None:
                data = found.read_bytes()
            else:  # not a shipped recipe, or not as shipped: keep what the manifest recorded
                dest = dest.with_suffix(".json")
                data = json.dumps(src.get("recipe", {}), indent=2).encode()
            if dest.relative_to(root).as_posix() not in copied["recipes"]:
                dest.parent.mkdir(parents=True, exist_ok=True)
                write_bytes_atomic(dest, data)
                copied["recipes"].append(dest.relative_to(root).as_posix())
        prof = src.get("perception")
        if prof:
            p = Path(prof) if Path(prof).suffix == ".toml" else (
                resource_dir("perception") / f"{prof}.toml")
            if p.is_file():
                dest = root / L.PROFILES_DIR / p.name
                dest.parent.mkdir(parents=True, exist_ok=True)
                write_bytes_atomic(dest, p.read_bytes())
                if dest.relative_to(root).as_posix() not in copied["profiles"]:
                    copied["profiles"].append(dest.relative_to(root).as_posix())
    return copied


def _public_rope(rope: Any) -> dict | None:
    """An ingested input's mapping (units, resampling, z offset, hook, action bounds: the
    manifest's `source.rope`) for the card; a hook named by file keeps only the file's name,
    never the ingesting machine's folders."""
    if not isinstance(rope, dict):
        return None
    out = dict(rope)
    hook = out.get("action_hook")
    if isinstance(hook, str) and ":" in hook:
        where, _, func = hook.rpartition(":")
        if where.endswith(".py"):
            out["action_hook"] = f"{Path(where).name}:{func}"
    return out


def _provenance(inputs: list[_Input], plan: SplitPlan, copied: dict[str, list[str]]) -> dict:
    ins = []
    for inp in inputs:
        m = inp.ds.manifest
        src = m.source
        ins.append({
            "name": inp.name, "kind": src.get("kind"), "format": src.get("format"),
            "recipe_name": src.get("recipe_name"), "seed": src.get("seed"),
            "perception": src.get("perception"), "recipe": src.get("recipe"),
            "rope": _public_rope(src.get("rope")), "episodes": m.n_episodes,
            "transitions": m.n_transitions, "schema_version": m.schema_version,
            "producer": m.producer, "manifest_sha256": inp.manifest_sha256,
            "rules": m.rules, "events": {k: v.get("count", 0) for k, v in m.events.items()},
        })
    return {
        "tool": "dlo-data", "tool_version": __version__,
        "schema_version": current_schema().version, "created": _now(),
        "seeds": {"split": plan.seed,
                  "generation": sorted({i["seed"] for i in ins if i["seed"] is not None})},
        "inputs": ins, "recipes": copied["recipes"], "profiles": copied["profiles"],
    }


def _check_output(out: Path, overwrite: bool) -> None:
    """May the release be written to `out`? Checked under the output lock (`claim_output`)."""
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise DloDataError("output folder exists and is not empty; choose a new folder"
                               + (" or pass --overwrite to replace this earlier release"
                                  if is_release_folder(out) else ""), file=str(out))
        if not is_release_folder(out):  # --overwrite replaces the folder: only ever an old release
            raise DloDataError("--overwrite replaces only an earlier release, and this folder "
                               "is not one; choose another output folder", file=str(out))


def build_release(
    sources: Sequence[str | Path], out: str | Path, options: ReleaseOptions | None = None
) -> Manifest:
    """Build a release folder at `out` from dataset folders; returns its manifest.

    The folder is built under a temporary name beside `out` and verified there; only a release
    that passes `verify` takes the name `out` (`store.publish`: an old release is swapped out,
    never removed first), so a failed one leaves nothing behind and an old one stays whole.
    The output's lock is held from the check that `out` may be written to the publish: a
    second release into the same output meanwhile is refused. Storage errors are one line.
    """
    opts = options or ReleaseOptions()
    out = Path(out)
    with one_line_os_errors(file=out), claim_output(out):
        _check_output(out, opts.overwrite)
        inputs = _open_inputs([Path(s) for s in sources])
        needed = sum(f.bytes for i in inputs for s in i.ds.manifest.shards
                     for f in (s.parquet, s.mcap) if f is not None)
        with one_line_os_errors(file=out, needed_bytes=needed):
            return _build(inputs, out, opts)


def _build(inputs: list[_Input], out: Path, opts: ReleaseOptions) -> Manifest:
    eps = _collect(inputs, opts)
    items = [SplitItem(e.new_id, (e.source, e.rope_id), e.group, e.rows - 1) for e in eps]
    plan = plan_splits(
        items,
        test_share=opts.test_share, val_share=opts.val_share, seed=opts.seed,
        real_unit=opts.group_real_by)
    for e in eps:
        e.split = plan.assignment[e.new_id]
    work = work_dir_for(out)
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir()
    try:
        index = EpisodeIndex()
        configs = sorted({e.source for e in eps}, key=L.CONFIGS.index)
        split_stats: dict[tuple[str, str], StatsAccumulator] = {}  # (config, split): each once
        episode_meta: dict[str, Any] = {}
        shards, summary = _write_shards(work, inputs, _buckets(eps, opts.target_shard_bytes),
                                        opts, index, split_stats, episode_meta)
        stats = {c: StatsAccumulator() for c in configs}
        for (c, _split), acc in split_stats.items():
            stats[c].merge(acc)
        train_stats = {c: split_stats.get((c, "train"), StatsAccumulator()) for c in configs}
        copied = _copy_recipes_and_profiles(work, inputs)
        total = StatsAccumulator()
        for acc in stats.values():
            total.merge(acc)
        by_new = {e.new_id: e for e in eps}
        release = {
            "name": opts.name, "version": opts.version,
            "pretty_name": opts.pretty_name or opts.name, "license": opts.license,
            "repo_id": opts.repo_id,
            "configs": configs, "splits": summary, "split_rule": plan.rule(),
            "split_warnings": split_warnings(items, plan),
            "rules": {c: _merged_rules([inputs[k] for k in sorted({e.input for e in eps
                                                                   if e.source == c})]).to_dict()
                      for c in configs},
            "origin": {"input": [inputs[by_new[i].input].name for i in index.id],
                       "episode_id": [by_new[i].orig_id for i in index.id]},
            "provenance": _provenance(inputs, plan, copied),
        }
        manifest = Manifest(
            schema_version=current_schema().version,
            producer={"tool": "dlo-data", "version": __version__, "stage": "release"},
            source={"kind": "release", "name": opts.name, "version": opts.version,
                    "release": release},
            rules=_merged_rules(inputs).to_dict(), shards=shards, episodes=index,
            stats=total.to_dict(), episode_meta=episode_meta,
        )
        manifest.save(work)
        (work / "meta").mkdir(exist_ok=True)
        write_bytes_atomic(work / L.STATS, json.dumps({  # train-only: what normalisers should use
            "all": {c: acc.to_dict() for c, acc in stats.items()},
            "train": {c: acc.to_dict() for c, acc in train_stats.items()}}).encode())
        if opts.mcap:
            from dlo_data.views import FOXGLOVE_LAYOUT

            write_bytes_atomic(work / L.FOXGLOVE, FOXGLOVE_LAYOUT.read_bytes())
        if opts.figures:
            from dlo_data.views.figures import write_card_figures

            write_card_figures(work)
        write_card(work)
        write_checksums(work, {f.path: f.sha256 for s in shards
                               for f in (s.parquet, s.mcap) if f is not None})
        if opts.verify:  # in full (unless these exact bytes passed before)
            from dlo_data.release.verify import ReleaseCheckError, verify_release

            # the shard files were hashed as they were committed (their manifest entries):
            # not hashed a second time here; the deep checks read them all
            known = {f.path: (f.bytes, f.sha256) for s in shards
                     for f in (s.parquet, s.mcap) if f is not None}
            report = verify_release(work, check_mcap=opts.mcap, jobs=resolve_jobs(opts.jobs),
                                    known_sha256=known)
            if not report.ok:
                raise ReleaseCheckError(report, file=str(out))
        publish_folder(work, out)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    return manifest

