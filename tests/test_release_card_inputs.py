"""The card describes each input from its manifest (issue 35 item 3): an ingested MuJoCo rope is
no Newton run, motion capture is no SAM3 perception, and units, resampling and the hook show."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from _ingest_helpers import nudge, rope_state
from _release_helpers import write_sim_input

from dlo_data.ingest import ingest
from dlo_data.ingest.rope_profile import RopeProfile
from dlo_data.release.build import ReleaseOptions, build_release
from dlo_data.release.card import parse_card
from dlo_data.release.verify import verify_release
from dlo_data.store.manifest import load_manifest

HOOK = '''
def mocap(fields, state):
    return {"left_active": True, "left_index": 0, "left_delta": [0.0, 0.0]}
'''


def _states(n: int, seed: int, points: int = 70) -> np.ndarray:
    rng = np.random.default_rng(seed)
    s = [rope_state(rng)]
    for _ in range(n - 1):
        s.append(nudge(s[-1], rng))
    out = np.stack(s)
    if points != 70:  # every fifth point: a coarser marker chain along the same rope
        out = out[:, ::5][:, :points]
    return out


def _ingested(base: Path, name: str, profile: RopeProfile, states: np.ndarray) -> Path:
    t = len(states) - 1
    files = base / f"{name}_raw"
    files.mkdir()
    np.savez(files / "run.npz", states=states, active=np.array([[True, False]] * t),
             index=np.array([[3, 0]] * t), delta=np.tile([[0.005, 0.0], [0.0, 0.0]], (t, 1, 1)),
             actions=np.zeros((t, 3)))
    summary = ingest(files, base / name, fmt="states", profile=profile)
    assert summary.transitions == t, summary.table()
    return base / name


@pytest.fixture(scope="module")
def release(tmp_path_factory: pytest.TempPathFactory) -> Path:
    base = tmp_path_factory.mktemp("cards")
    (base / "hook.py").write_text(HOOK)
    mujoco = _ingested(base, "mujoco", RopeProfile(source="sim"), _states(5, 1))
    mocap = _ingested(base, "mocap", RopeProfile(
        units="mm", resample=True, segment_length=0.05, spacing_tolerance=0.9,
        measured_by="motion-capture", max_move=0.4, action_hook=f"{base / 'hook.py'}:mocap"),
        _states(5, 2, points=14) * 1000.0)
    out = base / "REL"
    build_release([mujoco, mocap], out, ReleaseOptions(name="labs", mcap=False, figures=False,
                                                       jobs=1))
    return out


def test_an_ingested_input_is_described_from_its_manifest(release: Path) -> None:
    text = (release / "README.md").read_text()
    made = text[text.index("## How it was made"):text.index("## Figures")]
    assert "dlo-data generate" not in made and "Newton" not in made and "SAM3" not in made
    assert "### Simulation (ingested): `mujoco`" in made and "layout `states`" in made
    assert "### Real data: `mocap`" in made and "motion capture" in made
    assert "recorded in mm and converted to metres" in made
    assert "resampled to 70 points" in made
    assert "`hook.py:mocap`" in made and str(release.parent) not in text  # no local folders
    assert "`max_move` = 0.4 m" in made
    assert "not necessarily at rest" in text and "S, U and J" not in text
    tags = parse_card(text)["tags"]
    assert "newton-physics" not in tags and "real-robot" not in tags
    assert {"simulation", "real-world", "motion-capture"} <= set(tags)
    prov = load_manifest(release).source["release"]["provenance"]["inputs"]
    assert prov[1]["rope"]["units"] == "mm" and prov[1]["rope"]["resample"] is True
    assert prov[1]["rope"]["measured_by"] == "motion-capture"
    assert prov[0]["perception"] is None  # a states file is never perceived
    assert verify_release(release, check_mcap=False).ok


def test_a_generated_input_keeps_its_physics(tmp_path: Path) -> None:
    sim = write_sim_input(tmp_path / "sim", 6, 2)
    build_release([sim], tmp_path / "REL", ReleaseOptions(mcap=False, figures=False, jobs=1))
    text = (tmp_path / "REL" / "README.md").read_text()
    assert "dlo-data generate" in text and "Newton, VBD" in text
    assert "**Quasi-static**: each state" in text
    assert {"simulation", "newton-physics"} <= set(parse_card(text)["tags"])


def test_measured_by_is_checked() -> None:
    from dlo_data.ingest import IngestError

    with pytest.raises(IngestError, match="measured_by 'eyes'"):
        RopeProfile(measured_by="eyes")


def test_a_release_built_before_keeps_its_tags(release: Path, tmp_path: Path
                                                           ) -> None:
    """A release whose provenance inputs have no `rope` key (built before the card told inputs
    apart) keeps the tags by config its card carries: `verify` re-derives them."""
    import json
    import shutil

    from dlo_data.release.card import card_metadata

    old = tmp_path / "OLD"
    shutil.copytree(release, old)
    doc = json.loads((old / "manifest.json").read_text())
    for inp in doc["source"]["release"]["provenance"]["inputs"]:
        del inp["rope"]
    (old / "manifest.json").write_text(json.dumps(doc))
    tags = card_metadata(old, load_manifest(old))["tags"]
    assert "newton-physics" in tags and "real-robot" in tags
