"""An --action-hook sees every length in metres, like its state (issue 35 item 6): with
`--units mm` it used to get the recording's fields in mm beside a state in metres."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from _ingest_helpers import nudge, rope_state, write_tuple

from dlo_data.ingest import IngestError, ingest
from dlo_data.ingest.rope_profile import RopeProfile
from dlo_data.store.reader import open_dataset

HOOK = '''
import numpy as np

def rig(fields, state):
    """The rig's target as a delta: only right when fields and state share a unit."""
    s_obs = np.asarray(fields["s_obs"])
    if not np.allclose(s_obs, state, atol=1e-9):
        raise ValueError(f"s_obs {s_obs[0]} is not the state {state[0]}")
    link = int(fields["linkA"])
    tgt = np.asarray(fields["tgtA"])
    return {"left_active": True, "left_index": link,
            "left_delta": (tgt[:2] - state[link, :2]).tolist()}

def arrays(fields, state):
    nxt = np.asarray(fields["states_next"])
    ee = np.asarray(fields["ee_pos"])  # a length the layout cannot know: named in hook_lengths
    if not np.allclose(np.asarray(fields["states"]), state, atol=1e-9):  # units and z_offset
        raise ValueError(f"states {fields['states'][0]} is not the state {state[0]}")
    if not np.abs(nxt - state).max() < 0.05:
        raise ValueError(f"states_next {nxt[0]} is not in metres beside {state[0]}")
    if float(fields["force"]) != 2.5:
        raise ValueError("a force is passed as recorded")
    return {"left_active": True, "left_index": 3, "left_delta": (ee[:2] - state[3, :2]).tolist()}
'''


def _hook(tmp_path: Path, name: str) -> str:
    (tmp_path / "hook.py").write_text(HOOK)
    return f"{tmp_path / 'hook.py'}:{name}"


def test_a_tuple_hook_gets_millimetre_fields_in_metres(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    folder = tmp_path / "raw" / "collect_00"
    folder.mkdir(parents=True)
    s = rope_state(rng)
    deltas = []
    for k in range(3):
        s2 = nudge(s, rng)
        d = rng.uniform(-0.02, 0.02, size=2)
        deltas.append(d)
        write_tuple(folder / f"tuple_{k:03d}.npz", s * 1000.0, s2 * 1000.0, link_a=9,
                    tgt_a=np.r_[s[9, :2] + d, 0.05] * 1000.0, mode="A")
        s = s2
    summary = ingest(tmp_path / "raw", tmp_path / "ds", fmt="tuples",
                     profile=RopeProfile(units="mm", action_hook=_hook(tmp_path, "rig")))
    assert not summary.rejected, summary.table()
    ep = open_dataset(tmp_path / "ds").episode(0)
    np.testing.assert_allclose(ep.delta[:, 0], deltas, atol=1e-6)


def test_a_states_hook_gets_points_with_z_offset_and_named_lengths(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    states = [rope_state(rng)]
    for _ in range(3):
        states.append(nudge(states[-1], rng))
    st = np.stack(states)
    ee = st[:3, 3, :] + np.array([0.01, -0.005, 0.0])
    np.savez(tmp_path / "run.npz", states=st * 1000.0, ee_pos=ee * 1000.0,
             force=np.full(3, 2.5), actions=np.zeros((3, 2)))
    profile = RopeProfile(units="mm", z_offset=0.004, hook_lengths=["ee_pos"],
                          action_hook=_hook(tmp_path, "arrays"))
    summary = ingest(tmp_path / "run.npz", tmp_path / "ds", fmt="states", profile=profile)
    assert not summary.rejected, summary.table()
    ep = open_dataset(tmp_path / "ds").episode(0)
    np.testing.assert_allclose(ep.delta[:, 0], [[0.01, -0.005]] * 3, atol=1e-6)


def test_hook_lengths_must_be_field_names() -> None:
    with pytest.raises(IngestError, match="hook_lengths must be a list of field names"):
        RopeProfile(hook_lengths="ee_pos")  # type: ignore[arg-type]
    assert RopeProfile(hook_lengths=["a"]).geometry()["hook_lengths"] == ["a"]


def test_a_dataset_ingested_before_the_new_profile_keys_resumes(tmp_path: Path) -> None:
    """source.rope written without measured_by / hook_lengths (before they existed) is the
    same mapping as today's defaults: --resume is not refused for it."""
    import json

    rng = np.random.default_rng(6)
    folder = tmp_path / "raw" / "collect_00"
    folder.mkdir(parents=True)
    s = rope_state(rng)
    s2 = nudge(s, rng)
    write_tuple(folder / "tuple_000.npz", s, s2, link_a=9, tgt_a=np.r_[s[9, :2], 0.05],
                mode="A")
    ingest(tmp_path / "raw", tmp_path / "ds", fmt="tuples")
    man = tmp_path / "ds" / "manifest.json"
    doc = json.loads(man.read_text())
    for k in ("measured_by", "hook_lengths"):
        del doc["source"]["rope"][k]
    man.write_text(json.dumps(doc))
    again = ingest(tmp_path / "raw", tmp_path / "ds", fmt="tuples", resume=True)
    assert again.resumed == 1
