"""The release folder: named paths, and the Hugging Face `configs` / `dataset_info` metadata.

A release is one dlo-data dataset (manifest at the root, so `open_dataset(REL)` and
`dlo-data validate REL` work) whose shards are laid out the way the Hugging Face Hub reads them
without a loading script: `data/<config>/<split>-NNNNN-of-MMMMM.parquet`, one config per source
(`sim`, `real`), named in the card's YAML `configs:` block.
"""

from __future__ import annotations

import re
from typing import Any

from dlo_data.schema import FieldSpec, TransitionSchema, current_schema

CARD = "README.md"
CHECKSUMS = "checksums.sha256"
STATS = "meta/stats.json"
FOXGLOVE = "meta/foxglove_layout.json"
FIGURES_DIR = "figures"
RECIPES_DIR = "recipes"
PROFILES_DIR = "profiles"
CONFIGS = ("sim", "real")  # one per `source` value, in card order
FIGURES = {
    "action_split": "figures/action_split.png",
    "delta_magnitude": "figures/delta_magnitude.png",
    "grasp_index": "figures/grasp_index.png",
    "examples": "figures/examples.png",
}
SHARD_RE = re.compile(
    r"^data/(?P<config>\w+)/(?P<split>\w+)-(?P<i>\d{5})-of-(?P<n>\d{5})\.parquet$"
)


def parquet_path(config: str, split: str, i: int, n: int) -> str:
    return f"data/{config}/{split}-{i:05d}-of-{n:05d}.parquet"


def mcap_path(config: str, split: str, i: int, n: int) -> str:
    return f"mcap/{config}/{split}-{i:05d}-of-{n:05d}.mcap"


def data_files_glob(config: str, split: str) -> str:
    return f"data/{config}/{split}-*.parquet"


def _feature_yaml(f: FieldSpec) -> dict[str, Any]:
    """One column as `datasets` writes it in a card.

    Fixed shapes are flat fixed-size lists (docs/findings.md, 'State column layout').
    """
    if f.shape:
        return {"name": f.name, "list": f.type, "length": f.size}
    return {"name": f.name, "dtype": f.type}


def features_yaml(schema: TransitionSchema | None = None) -> list[dict[str, Any]]:
    """`dataset_info.features` for the card, in column order; equals datasets' own rendering.

    The schema's columns, then the release's own `has_action` (`dlo_data.release.rows`).
    """
    from dlo_data.release.rows import HAS_ACTION

    return [_feature_yaml(f) for f in (schema or current_schema()).fields] + [
        {"name": HAS_ACTION, "dtype": "bool"}]


def configs_yaml(splits_present: dict[str, list[str]], default: str | None) -> list[dict]:
    """The card's `configs:` list: one entry per config with `data_files` per split."""
    out = []
    for config, splits in splits_present.items():
        entry: dict[str, Any] = {
            "config_name": config,
            "data_files": [{"split": s, "path": data_files_glob(config, s)} for s in splits],
        }
        if config == default:
            entry["default"] = True
        out.append(entry)
    return out
