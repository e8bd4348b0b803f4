"""The dataset card (`README.md`): Hugging Face YAML metadata plus prose, from `cards/`.

Everything the card states is computed from the release folder itself (manifest, meta/stats.json,
the schema, the files on disk), so `dlo-data verify` can re-derive the metadata and compare.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from string import Template
from typing import Any

from dlo_data.errors import DloDataError
from dlo_data.release import layout as L
from dlo_data.release.card_inputs import MEASURED, InputStory, mapping_text, states_text, story
from dlo_data.release.splits import SPLITS
from dlo_data.resources import resource_dir
from dlo_data.schema import current_schema
from dlo_data.stats import StatsAccumulator
from dlo_data.store.atomic import write_bytes_atomic
from dlo_data.store.manifest import Manifest, load_manifest

TEMPLATE = "dataset_card.md"
REAL_LIMITS = "real_limits.md"  # the card's limits of real data, when a `real` config exists
NO_REAL = ("- **No real data** in this release: every state is simulated (see How it was made), "
           "so nothing here measures perception noise or real-rope stiffness.")
TAGS = ["robotics", "deformable-linear-object", "rope", "dynamics-model", "bimanual",
        "manipulation", "dlo-data"]
_SIZE_BOUNDS = [(1_000, "n<1K"), (10_000, "1K<n<10K"), (100_000, "10K<n<100K"),
                (1_000_000, "100K<n<1M"), (10_000_000, "1M<n<10M"), (100_000_000, "10M<n<100M")]


def _release(m: Manifest) -> dict[str, Any]:
    from dlo_data.release.block import release_block

    return release_block(m)


def size_category(rows: int) -> str:
    for bound, name in _SIZE_BOUNDS:
        if rows < bound:
            return name
    return "n>100M"


def card_metadata(root: Path, manifest: Manifest | None = None) -> dict[str, Any]:
    """The YAML block: what the Hub needs to show and load every config and split."""
    m = manifest or load_manifest(root)
    rel = _release(m)
    splits: dict[str, dict[str, dict]] = rel["splits"]
    default = next((c for c in L.CONFIGS if c in splits), None)
    features = L.features_yaml()
    info = []
    for config, by_split in splits.items():
        info.append({
            "config_name": config,
            "features": features,
            "splits": [{"name": s, "num_bytes": d["num_bytes"], "num_examples": d["rows"]}
                       for s, d in by_split.items()],
            "download_size": sum(d["parquet_bytes"] for d in by_split.values()),
            "dataset_size": sum(d["num_bytes"] for d in by_split.values()),
        })
    return {
        "pretty_name": rel.get("pretty_name") or rel["name"],
        "license": rel.get("license", "cc-by-4.0"),
        "task_categories": ["robotics"],
        "tags": TAGS + input_tags(rel),
        "size_categories": [size_category(m.n_rows)],
        "configs": L.configs_yaml({c: list(s) for c, s in splits.items()}, default),
        "dataset_info": info,
    }


def _yaml(doc: dict[str, Any]) -> str:
    try:
        import yaml
    except ImportError:  # JSON is valid YAML: the Hub reads it all the same
        return json.dumps(doc, indent=1)

    class _NoAliases(yaml.SafeDumper):  # repeated feature lists written out, not as &anchors
        def ignore_aliases(self, data: Any) -> bool:
            return True

    return yaml.dump(doc, Dumper=_NoAliases, sort_keys=False, width=100).rstrip()


def parse_card(text: str, *, file: str | None = None) -> dict[str, Any]:
    """The YAML front matter of a card as a dict."""
    import yaml

    if not text.startswith("---\n"):
        raise DloDataError("card has no YAML front matter ('---' on the first line)", file=file)
    end = text.find("\n---\n", 4)
    if end < 0:
        raise DloDataError("card's YAML front matter is not closed by '---'", file=file)
    try:
        doc = yaml.safe_load(text[4:end])
    except yaml.YAMLError as exc:
        raise DloDataError(f"card's YAML front matter does not parse ({exc})", file=file) from exc
    if not isinstance(doc, dict):
        raise DloDataError("card's YAML front matter is not a mapping", file=file)
    return doc


# -- prose sections -----------------------------------------------------------------------
def _n(x: int) -> str:
    return f"{x:,}"


def _mb(b: int) -> str:
    return f"{b / 1e6:.1f} MB" if b >= 1e5 else f"{b / 1e3:.1f} kB"


def _field_table() -> str:
    scope = {"step": "every row", "transition": "all rows but the last",
             "diagnostic": "all rows but the last (may be null)", "quality": "optional"}
    rows = []
    for f in current_schema().fields:
        shape = "x".join(map(str, f.shape)) if f.shape else "scalar"
        stored = f"`list<{f.type}, {f.size}>`" if f.shape else f"`{f.type}`"
        # Markdown would read <...> as an HTML tag and | as a cell border
        desc = f.description.replace("|", "\\|").replace("<", "&lt;").replace(">", "&gt;")
        if f.enum:
            desc += f" One of: {', '.join(f.enum)}."
        rows.append(f"| `{f.name}` | {stored} | {shape} | {f.unit or '-'} | {scope[f.scope]} | "
                    f"{desc} |")
    from dlo_data.release.rows import HAS_ACTION, HAS_ACTION_DESCRIPTION

    rows.append(f"| `{HAS_ACTION}` | `bool` | scalar | - | every row (release only) | "
                f"{HAS_ACTION_DESCRIPTION} |")
    return "\n".join(rows)


def _physics_table(recipe: dict[str, Any]) -> str:
    r, s = recipe.get("rope", {}), recipe.get("solver", {})
    g, st, a = recipe.get("grasp", {}), recipe.get("settle", {}), recipe.get("actions", {})
    sh = recipe.get("initial_shape") or recipe.get("shape", {})
    rows: list[tuple[str, Any]] = [
        ("engine / solver", "Newton, VBD (Vertex Block Descent) cable"),
        ("segments", f"{r.get('segments', '?')} capsules"),
        ("segment length", f"{r.get('segment_length', '?')} m"),
        ("segment radius", f"{r.get('radius', '?')} m"),
    ]
    if "segments" in r and "segment_length" in r:
        rows.append(("rope length", f"{r['segments'] * r['segment_length']:.2f} m"))
    if "stiffness" in r:
        conv = r.get("bend_stiffness_convention", "")
        per_joint = r.get("bend_stiffness_per_joint")
        extra = f" ({conv}; {per_joint:g} N m/rad per joint)" if per_joint is not None else ""
        rows.append(("stiffness", f"{r['stiffness']}{extra}"))
    for key, label, unit in (("friction", "friction", ""), ("density", "density", " kg/m^3"),
                             ("stretch_stiffness", "stretch stiffness", " N/m"),
                             ("bend_damping", "bend damping", " N m s/rad")):
        if key in r:
            rows.append((label, f"{r[key]}{unit}"))
    if s:
        rows.append(("time step", f"{s.get('fps', '?')} frames/s x {s.get('substeps', '?')} "
                                  f"substeps, {s.get('iterations', '?')} VBD iterations"))
    if g:
        rows.append(("grasp", f"lift {g.get('lift_height', '?')} m in {g.get('lift_time', '?')} s,"
                              f" move in {g.get('move_time', '?')} s, lower in "
                              f"{g.get('lower_time', '?')} s, release"))
    if st:
        rows.append(("rest criterion", f"max segment motion < {st.get('motion_threshold', '?')} m"
                     f" over {st.get('window_frames', '?')} frames, {st.get('quiet_windows', '?')}"
                     f" times in a row (give up after {st.get('max_frames', '?')} frames)"))
    if sh:
        rows.append(("initial shape", f"{sh.get('law', '?')}, random planar curve without "
                                      "self-contact, settled before step 0"))
    if a:
        rows.append(("action law", f"{a.get('p_left', '?'):.0%} left / {a.get('p_right', 0):.0%} "
                     f"right / {a.get('p_both', 0):.0%} both; grasp index uniform over the "
                     f"segments; direction uniform in [0, 2 pi); delta magnitude uniform in "
                     f"[{a.get('delta_min', 0) * 1e3:g}, {a.get('delta_max', 0) * 1e3:g}] mm; "
                     f"bimanual grasps >= {a.get('min_bimanual_gap', '?')} segments apart"))
    body = "\n".join(f"| {k} | {str(v).replace('|', '/')} |" for k, v in rows)
    return "| parameter | value |\n|---|---|\n" + body


def _stories(rel: dict[str, Any]) -> list[tuple[dict[str, Any], InputStory]]:
    return [(i, story(i)) for i in rel["provenance"]["inputs"]]


# The tags by config that releases built before the card told inputs apart carry; `verify`
# re-derives the YAML, so those releases (whose provenance inputs have no `rope` key) keep them.
LEGACY_CONFIG_TAGS = {"sim": ["simulation", "newton-physics"], "real": ["real-robot"]}


def input_tags(rel: dict[str, Any]) -> list[str]:
    """The Hub tags the inputs earn (a MuJoCo rope ingested as sim is no Newton run)."""
    if any("rope" not in i for i in rel["provenance"]["inputs"]):
        return [t for c in L.CONFIGS if c in rel["splits"] for t in LEGACY_CONFIG_TAGS.get(c, [])]
    out: list[str] = []
    for _, s in _stories(rel):
        out += [t for t in s.tags if t not in out]
    return out


def _how_made(rel: dict[str, Any], m: Manifest) -> str:
    parts = []
    for inp, s in _stories(rel):
        if s.origin == "generated":
            parts.append(_generated(inp))
        elif s.origin == "ingested":
            parts.append(_ingested(inp, s))
        else:
            parts.append(
                f"### {'Simulation' if inp.get('kind') == 'sim' else 'Real data'}: "
                f"`{inp['name']}`\n\nThe input's manifest records neither a generation recipe "
                "nor an ingest layout, so nothing more is known of how it was made.")
    return "\n\n".join(parts) if parts else "No inputs recorded."


def _generated(inp: dict[str, Any]) -> str:
    return (
        f"### Simulation: `{inp['name']}`\n\nGenerated by `dlo-data generate` with the recipe "
        f"`{inp.get('recipe_name')}` (seed {inp.get('seed')}; copied into `recipes/`). A rope "
        "is placed at random on a flat ground plane; at every step one or both grippers grasp "
        "a segment, lift it vertically, translate it in the plane by the commanded delta, "
        "lower it and release; the next state is recorded once the rope is at rest (the "
        "paper's Sec. III). Each episode's initial shape and actions are a pure function of "
        "(recipe, seed, episode index).\n\n" + _physics_table(inp.get("recipe") or {}))


def _ingested(inp: dict[str, Any], s: InputStory) -> str:
    rope = inp.get("rope") or {}
    head = "Real robot" if s.states_by in ("rig", "dlo-perception") else (
        "Simulation (ingested)" if inp.get("kind") == "sim" else "Real data")
    what = "simulated recordings" if inp.get("kind") == "sim" else "recordings"
    if s.states_by == "rig":
        action = ("Each action is what the robot executed: per hand the grasped segment and the "
                  "in-plane displacement of its target; a hand that did not execute is idle. "
                  "Steps the rig flagged (non-zero return code, a hand not executed, non-finite "
                  "states, duplicates) were dropped and split their episode, so no episode "
                  "holds a transition that did not happen.")
    else:
        action = ("Each action is the recording's, as the schema's bimanual action (per hand the "
                  "grasped point and its in-plane move). A state or step ingest rejected was "
                  "dropped and split its episode, so no episode holds a transition that was not "
                  "recorded. States are the recording's frames, not necessarily at rest; "
                  "the `timestamp` column holds the recording's clock where it had one "
                  "(`dlo.timestamp_ns` in a LeRobot export).")
    return (f"### {head}: `{inp['name']}`\n\nIngested by `dlo-data ingest` (layout "
            f"`{inp.get('format')}`) from {what}. {states_text(s, inp)} "
            f"{mapping_text(rope) if s.states_by not in ('dlo-perception', 'rig') else ''}".rstrip()
            + f" {action}" + _ingest_events(inp.get("events") or {}))


def _quasi_static(rel: dict[str, Any]) -> str:
    """The limits bullet on states at rest: true of generated runs and the rig, not of others."""
    rest = [f"`{i['name']}`" for i, s in _stories(rel) if s.quasi_static]
    frames = [f"`{i['name']}`" for i, s in _stories(rel) if not s.quasi_static]
    out = []
    if rest:
        out.append("- **Quasi-static**" + (f" ({', '.join(rest)})" if frames else "") +
                    ": each state is recorded at rest after the rope settled; there is no "
                    "information about the motion in between, nor about velocities or contact "
                    "forces.")
    if frames:
        out.append(f"- **Recorded frames** ({', '.join(frames)}): states are the recordings' "
                   "frames as ingested, not necessarily at rest; read their clock from the "
                   "`timestamp` column (`dlo.timestamp_ns` in a LeRobot export). It is float64, "
                   "but `with_format(\"numpy\")` and `with_format(\"torch\")` hand it out as "
                   "float32, which collapses absolute (Unix) times: read it as "
                   "`ds[\"timestamp\"]`, with pandas, or `with_format(\"numpy\", "
                   "columns=[\"timestamp\"], dtype=np.float64)`.")
    return "\n".join(out)


def _when_recorded(rel: dict[str, Any]) -> str:
    """When the summary says states were recorded: at rest only where that is true."""
    rest = [s.quasi_static for _, s in _stories(rel)]
    if all(rest):
        return "recorded at rest after each action."
    if not any(rest):
        return "as the recordings gave it (see How it was made)."
    return ("recorded at rest after each action in generated and rig inputs, as the recording "
            "gave it in other ingested ones (see How it was made).")


def _real_limits(rel: dict[str, Any]) -> str:
    """The limits of real data: the rig's (perception noise, MPC runs) only for rig inputs."""
    if "real" not in rel["splits"]:
        return NO_REAL
    out = []
    real = [(i, s) for i, s in _stories(rel) if i.get("kind") == "real"]
    if any(s.states_by == "rig" for _, s in real):
        out.append((resource_dir("cards") / REAL_LIMITS).read_text().rstrip("\n"))
    for inp, s in real:
        if s.states_by == "rig":
            continue
        how = ("dlo-data's perception (see docs/ingest.md for its measured error)"
               if s.states_by == "dlo-perception" else MEASURED.get(s.states_by)
               or "a measurement the input does not record")
        out.append(f"- **Real data** (`{inp['name']}`): the states come from {how}; their "
                   "noise is that measurement's, not the paper rig's.")
    return "\n".join(out)


def _ingest_events(events: dict[str, int]) -> str:
    """What the ingest left out, from the input manifest's event counts."""
    rejected = {k.split(":", 1)[1]: v for k, v in events.items() if k.startswith("rejected:")}
    parts = [f"{v:,} {k.replace('_', ' ')}" for k, v in sorted(rejected.items())]
    if events.get("skipped_recording"):
        parts.append(f"{events['skipped_recording']:,} whole recording(s) skipped")
    return f" Left out while ingesting: {', '.join(parts)}." if parts else (
        " Nothing was left out while ingesting.")


def _figures(root: Path) -> str:
    captions = {
        "action_split": "Action split per config: left hand only, right hand only, both hands.",
        "delta_magnitude": "Commanded delta magnitude |delta| of the active hands (mm).",
        "grasp_index": "Grasp index histogram: which segments were grasped (0..69).",
        "examples": "Example episodes: rope states over time (light to dark), grasp points and "
                    "commanded deltas (left blue, right orange).",
    }
    out = [f"![{captions[k]}]({p})\n\n*{captions[k]}*" for k, p in L.FIGURES.items()
           if (root / p).exists()]
    none = "Figures were not rendered (`dlo-data plot . --out figures`)."
    return "\n\n".join(out) if out else none


def _tree(rel: dict[str, Any], has_mcap: bool) -> str:
    rows = [("README.md", "this card"),
            ("manifest.json", "dlo-data manifest: shards, episode index, splits, provenance"),
            ("checksums.sha256", "sha256 of every file"),
            ("meta/stats.json", "per-config statistics")]
    if has_mcap:
        rows.append(("meta/foxglove_layout.json", "Foxglove layout for the MCAP files"))
    for config, by_split in rel["splits"].items():
        for split, d in by_split.items():
            rows.append((f"data/{config}/{split}-*.parquet", f"{len(d['files'])} file(s), "
                         f"{d['episodes']:,} episodes"))
    if has_mcap:
        rows.append(("mcap/<config>/<split>-*.mcap", "the same episodes for Foxglove"))
    rows += [("figures/*.png", "the figures of this card"),
             ("recipes/, profiles/", "generation recipes and perception profiles used")]
    width = max(len(k) for k, _ in rows) + 2
    return "\n".join(f"{k.ljust(width)}{v}" for k, v in rows)


def read_release_stats(path: Path) -> dict[str, dict[str, Any]]:
    """meta/stats.json, bounded (store/jsonread.py) and shaped {"all"|"train": {config: block}};
    anything else one `DatasetCorruptError` line (a non-UTF-8 file crashed `verify`)."""
    from dlo_data.errors import DatasetCorruptError
    from dlo_data.store.jsonread import read_json

    doc = read_json(path, what="statistics file")
    if not (isinstance(doc, dict) and isinstance(doc.get("all"), dict)
            and all(isinstance(v, dict) for v in doc.values())):
        raise DatasetCorruptError('statistics file is not {"all": {config: stats}, ...}',
                                  file=str(path))
    return doc


def _stats_text(root: Path) -> str:
    path = root / L.STATS
    if not path.exists():
        return "No statistics file."
    doc = read_release_stats(path)["all"]
    rows = []
    for config, d in doc.items():
        acc = StatsAccumulator.parse(d, file=f"{path} all.{config}")
        total = max(sum(acc.split.values()), 1)
        split = ", ".join(f"{k} {v:,} ({v / total:.1%})" for k, v in acc.split.items())
        st, mag = acc.fields["state"], acc.fields["delta_magnitude"]
        disp = acc.fields["displacement"]
        mean = ", ".join(f"{x:.3f}" for x in st.mean)
        std = ", ".join(f"{x:.3f}" for x in st.std)
        dmag = (f"{mag.mean[0] * 1e3:.1f} mm (min {mag.minimum[0] * 1e3:.1f}, max "
                f"{mag.maximum[0] * 1e3:.1f})") if mag.count else "-"
        dstd = ", ".join(f"{x * 1e3:.2f}" for x in disp.std)
        rows.append(f"| {config} | {split} | ({mean}) m | ({std}) m | {dmag} | ({dstd}) mm |")
    head = ("| config | action split (transitions) | state mean (x, y, z) | state std | "
            "mean delta magnitude | per-step displacement std |\n|---|---|---|---|---|---|\n")
    return ("Computed over all splits. `meta/stats.json` holds the full per-dimension moments, "
            "quantiles and histograms per config, under `all` (every split, as in this table) "
            "and `train` (the train split only: normalise with these, so nothing of validation "
            "or test leaks into training; `dlo_data.stats.StatsAccumulator.from_dict` reads "
            "either, and a zero-variance dimension gets std 1).\n\n" + head + "\n".join(rows))


def _splits_text(rel: dict[str, Any]) -> str:
    r = rel["split_rule"]
    return (f"Splits are by **episode**, deterministic (seed {r['seed']}), stratified by source "
            f"and rope: in every (source, rope) stratum about {r['test_share']:.0%} of the "
            f"episodes go to `test` (the paper holds out 10 %) and {r['val_share']:.0%} to "
            "`validation`, the rest to `train`. " + (
                "Real episodes of one run or recording (an MPC run) are kept whole in one "
                "split, so correlated transitions never straddle train and test. "
                if r.get("real_unit", "run") == "run" else
                "Real episodes were split **one by one** (`--group-real-by episode`): episodes "
                "of one run are correlated, so real validation and test scores are optimistic. "
            ) + "The episode ids of every split are listed in `manifest.json` under "
            "`source.release.splits`; no episode is in two splits." + _empty_splits(rel))


def _empty_splits(rel: dict[str, Any]) -> str:
    missing = [f"`{c}/{s}`" for c, by in rel["splits"].items() for s in SPLITS if s not in by]
    if not missing:
        return ""
    return (f" Splits without episodes are left out of the configs: {', '.join(missing)} (a "
            "stratum too small for its share, or runs larger than the share, stay in train).")


def _split_notes(rel: dict[str, Any]) -> str:
    """The split warnings, up front under the summary table (empty when there are none)."""
    notes = rel.get("split_warnings") or []
    return "".join(f"\n> **Splits:** {n}\n" for n in notes)


def render_card(root: Path, manifest: Manifest | None = None) -> str:
    m = manifest or load_manifest(root)
    rel = _release(m)
    meta = card_metadata(root, m)
    prov = rel["provenance"]
    ropes: dict[str, set[str]] = {}
    for src, rope in zip(m.episodes.source, m.episodes.rope_id):
        ropes.setdefault(src, set()).add(rope)
    summary_rows, split_rows = [], []
    rope_of = dict(zip(m.episodes.id, m.episodes.rope_id))
    for config, by_split in rel["splits"].items():
        tot = {k: sum(d[k] for d in by_split.values())
               for k in ("episodes", "transitions", "rows", "parquet_bytes")}
        summary_rows.append(f"| `{config}` | {_n(tot['episodes'])} | {_n(tot['transitions'])} | "
                            f"{_n(tot['rows'])} | {', '.join(sorted(ropes.get(config, [])))} | "
                            f"{_mb(tot['parquet_bytes'])} |")
        for split, d in by_split.items():
            per_rope = Counter(rope_of[e] for e in d["episode_ids"])
            ropes_txt = ", ".join(f"{r} {n:,}" for r, n in sorted(per_rope.items()))
            split_rows.append(f"| `{config}` | `{split}` | {_n(d['episodes'])} | "
                              f"{_n(d['transitions'])} | {_n(d['rows'])} | {ropes_txt} | "
                              f"{len(d['files'])} |")
    configs = " and ".join(f"`{c}`" for c in rel["splits"])
    summary = (f"Rope (deformable linear object) dynamics: {_n(m.n_transitions)} transitions "
               f"(s_t, u_t, s_t+1) in {_n(m.n_episodes)} episodes, configs {configs}. A rope of 70 "
               "segments lies on a table and is manipulated by bimanual pick-lift-move-place "
               "actions u_t = (u^L, u^R), u^A = (active, grasp index, in-plane delta), the "
               "setting of ForwardDLO (see Citation). The state s_t is the 3D position of the 70 "
               "segment centres, " + _when_recorded(rel))
    recipes = prov.get("recipes", []) + prov.get("profiles", [])
    recipes_text = ("Recipes and profiles used: " + ", ".join(f"`{p}`" for p in recipes) + "."
                    if recipes else "")
    template = Template((resource_dir("cards") / TEMPLATE).read_text())
    return template.substitute(
        yaml=_yaml(meta), pretty_name=meta["pretty_name"], summary=summary,
        summary_table="\n".join(summary_rows), split_notes=_split_notes(rel),
        name=rel["name"], version=rel["version"],
        tool_version=prov["tool_version"], schema_version=prov["schema_version"],
        repo_hint=rel.get("repo_id") or f"<user>/{rel['name']}",
        tree=_tree(rel, any(s.mcap for s in m.shards)),
        field_table=_field_table(), how_made=_how_made(rel, m), figures=_figures(root),
        splits_text=_splits_text(rel), splits_table="\n".join(split_rows),
        stats_text=_stats_text(root), recipes_text=recipes_text,
        provenance=json.dumps(_public_provenance(prov), indent=2), license=meta["license"],
        real_limits=_real_limits(rel), quasi_static=_quasi_static(rel),
        quick_config=next(iter(rel["splits"]), "sim"),
        config_list=", ".join(f"`{c}`" for c in rel["splits"]), sim_to_real=_sim_to_real(rel),
    )


def _sim_to_real(rel: dict[str, Any]) -> str:
    """The sim-to-real use, with the paper's claim (one sim rope, stiffer real ropes) only where
    it is true: generated runs beside the rig's recordings. Other labs' data says nothing of it."""
    if not {"sim", "real"} <= set(rel["splits"]):
        return ""
    stories = [s for _, s in _stories(rel)]
    if all(s.states_by in ("newton", "rig") for s in stories):
        return ("; sim-to-real transfer studies (the `sim` config has one rope and one physics "
                "configuration on purpose, the `real` ropes are stiffer than the simulated one)")
    return "; sim-to-real transfer studies (compare the inputs' ropes under How it was made)"


def _public_provenance(prov: dict[str, Any]) -> dict[str, Any]:
    """The provenance without bulky copies (recipes are in recipes/, rules in the manifest)."""
    out = dict(prov)
    out["inputs"] = [{k: v for k, v in i.items() if k not in ("recipe", "rules")}
                     for i in prov["inputs"]]
    return out


def write_card(root: Path, manifest: Manifest | None = None) -> None:
    write_bytes_atomic(root / L.CARD, render_card(root, manifest).encode())
