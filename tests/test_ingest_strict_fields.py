"""Rig action fields parsed strictly in every layout (issue 33, item 3).

`execA` given as the string "false" was taken as executed (Python truthiness), a grasp index
3.7 was stored as 3 (tuples, frames.jsonl, ALOHA `/rope_action/index`) or rounded to 4
(LeRobot), and a complex128 state lost its imaginary part with only a numpy warning.
"""

from __future__ import annotations

import warnings

import h5py
import numpy as np
import pytest
from _ingest_helpers import nudge, rope_state, write_chain, write_tuple

from dlo_data.ingest import IngestError, ingest, lerobot
from dlo_data.ingest.rgbd import _rig_rows


def _rig_with(tmp_path, **fields):
    """Five chained tuples; tuple 2 carries `fields` (overriding what write_tuple stores)."""
    src = tmp_path / "collect_0"
    made = write_chain(src, np.random.default_rng(3), 5)
    t = made[2]
    base = {"link_a": 12, "tgt_a": np.r_[t["s_obs"][12, :2] + 0.01, 0.05]}
    write_tuple(src / "tuple_002.npz", t["s_obs"], t["s_next"], **base)
    with np.load(src / "tuple_002.npz") as z:
        arrays = {**dict(z), **fields}
    np.savez(src / "tuple_002.npz", **arrays)
    return src


@pytest.mark.parametrize(("fields", "words"), [
    ({"execA": np.str_("false")}, "execA must be true or false, got 'false'"),
    ({"execA": np.int64(2)}, "execA must be true or false, got 2"),
    ({"linkA": np.float64(12.7)}, "linkA must be a whole number, got 12.7"),
    ({"rc": np.str_("0")}, "rc must be a whole number, got '0'"),
    ({"tgtA": np.array([0.1, 0.1, 0.05]) + 0j},
     "tgtA must hold real numbers, got dtype complex128"),
])
def test_a_misstated_rig_field_drops_its_tuple_named(tmp_path, fields, words):
    src = _rig_with(tmp_path, **fields)
    summary = ingest(src, tmp_path / "ds", fmt="tuples")
    assert summary.rejected == {"bad_action": 1}
    rej = summary.rejections[0]
    assert rej.file.endswith("tuple_002.npz") and words in rej.message
    assert (summary.episodes, summary.transitions) == (2, 4)  # split at the dropped tuple


def test_an_unknown_mode_drops_its_tuple_named(tmp_path):
    """The rig writes mode A, B or bimanual; "zzz" was accepted silently (issue 33 re-run)."""
    src = _rig_with(tmp_path, mode=np.str_("zzz"))
    summary = ingest(src, tmp_path / "ds", fmt="tuples")
    assert summary.rejected == {"mode_mismatch": 1}
    rej = summary.rejections[0]
    assert rej.file.endswith("tuple_002.npz") and "'zzz', not one of A, B, bimanual" in rej.message
    assert (summary.episodes, summary.transitions) == (2, 4)


def test_whole_and_numpy_typed_fields_still_read(tmp_path):
    src = _rig_with(tmp_path, linkA=np.float64(12.0), execA=np.int64(1), rc=np.int32(0))
    summary = ingest(src, tmp_path / "ds", fmt="tuples")
    assert not summary.rejected and summary.transitions == 5


def test_a_complex_state_is_refused_not_cast(tmp_path):
    src = tmp_path / "collect_0"
    write_chain(src, np.random.default_rng(4), 3)
    with np.load(src / "tuple_001.npz") as z:
        arrays = dict(z)
    arrays["s_next"] = arrays["s_next"] + 1e-3j
    np.savez(src / "tuple_001.npz", **arrays)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no ComplexWarning: refused before any cast
        summary = ingest(src, tmp_path / "ds", fmt="tuples")
    assert summary.rejected == {"bad_dtype": 1}
    assert "s_next has dtype complex128" in summary.rejections[0].message


@pytest.mark.parametrize(("field", "value", "words"), [
    ("execA", "false", "execA must be true or false"),
    ("linkA", 10.7, "linkA must be a whole number, got 10.7"),
])
def test_frames_jsonl_rig_fields_are_strict(field, value, words):
    s = rope_state(np.random.default_rng(5))
    row = {"tgtA": [float(s[10, 0]) + 0.01, float(s[10, 1]), 0.05], "linkA": 10, "tgtB": None,
           "linkB": -1}
    _rig_rows([row, row, row], "frames.jsonl")  # the good rows read
    with pytest.raises(IngestError, match=words) as e:
        _rig_rows([row, {**row, field: value}, row], "frames.jsonl")
    assert e.value.frame == 1 and "frames.jsonl" in str(e.value)


def _aloha(path, **override):
    rng = np.random.default_rng(6)
    s = [rope_state(rng)]
    for _ in range(3):
        s.append(nudge(s[-1], rng))
    g_data = {"active": np.array([[True, False]] * 3), "index": np.array([[3, 0]] * 3),
              "delta": np.tile([[0.01, 0.0], [0.0, 0.0]], (3, 1, 1))}
    g_data.update(override)
    with h5py.File(path, "w") as f:
        f.create_dataset("rope_state", data=override.pop("rope_state", np.stack(s)))
        g = f.create_group("rope_action")
        for k, v in g_data.items():
            if k != "rope_state":
                g.create_dataset(k, data=v)


@pytest.mark.parametrize(("override", "words"), [
    ({"index": np.array([[3.0, 0], [3.7, 0], [3.0, 0]])},
     r"/rope_action/index\[1, 0\] is 3.7: grasp indices must be whole"),
    ({"active": np.array([[1.0, 0], [0.5, 0], [1.0, 0]])},
     r"/rope_action/active\[1, 0\] is 0.5"),
    ({"delta": np.tile([[0.01, 0.0], [0.0, 0.0]], (3, 1, 1)) + 0j},
     "/rope_action/delta has dtype complex128"),
    ({"rope_state": np.zeros((4, 70, 3), np.complex128)}, "/rope_state has dtype complex128"),
])
def test_aloha_rope_action_fields_are_strict(tmp_path, override, words):
    p = tmp_path / "episode_0.hdf5"
    _aloha(p, **override)
    with pytest.raises(IngestError, match=words):
        ingest(p, tmp_path / "ds", fmt="aloha-hdf5", strict=True)


def test_aloha_whole_float_indices_still_read(tmp_path):
    p = tmp_path / "episode_0.hdf5"
    _aloha(p, index=np.array([[3.0, np.nan]] * 3))  # idle hand NaN: ignored
    assert ingest(p, tmp_path / "ds", fmt="aloha-hdf5").transitions == 3


@pytest.mark.parametrize(("vector", "words"), [
    ([1, 3.7, 0.01, 0, 0, 0, 0, 0], "left_index must be a whole number, got 3.7"),
    ([0.5, 3, 0.01, 0, 0, 0, 0, 0], "left_active must be true or false, got 0.5"),
])
def test_lerobot_rope_action_is_not_rounded(vector, words):
    good = {"rope_action": [1, 3, 0.01, 0, 0, 0, 0, 0]}
    assert lerobot._actions([good, good], "rope_action", "x")[0].left.index == 3
    with pytest.raises(IngestError, match=words):
        lerobot._actions([good, {"rope_action": vector}, good], "rope_action", "x")
