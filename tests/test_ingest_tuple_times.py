"""`tuples` keeps a recording's clock (issue 35 item 7): `t_obs`/`t_next` in each tuple become the
episode's timestamps, where a motion-capture clock used to become 0, 1, 2, ..."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from _ingest_helpers import nudge, rope_state, write_tuple

from dlo_data.ingest import ingest
from dlo_data.store.reader import open_dataset
from dlo_data.validate import validate_dataset

T0 = 1766390400.0  # absolute Unix times, as a motion-capture clock gives them


def _chain(folder: Path, times: list[tuple[float, float] | None], seed: int = 3) -> None:
    folder.mkdir(parents=True)
    rng = np.random.default_rng(seed)
    s = rope_state(rng)
    for k, t in enumerate(times):
        s2 = nudge(s, rng)
        extra = {} if t is None else {"t_obs": np.float64(t[0]), "t_next": np.float64(t[1])}
        write_tuple(folder / f"tuple_{k:03d}.npz", s, s2, link_a=5,
                    tgt_a=np.r_[s[5, :2] + 0.01, 0.05], mode="A", **extra)
        s = s2


def test_tuple_times_become_the_episode_timestamps(tmp_path: Path) -> None:
    times = [(T0 + 0.1 * k, T0 + 0.1 * (k + 1)) for k in range(4)]
    _chain(tmp_path / "raw" / "collect_0", times)
    summary = ingest(tmp_path / "raw", tmp_path / "ds", fmt="tuples")
    assert not summary.rejected and summary.transitions == 4
    assert validate_dataset(tmp_path / "ds").ok
    ep = open_dataset(tmp_path / "ds").episode(0)
    np.testing.assert_array_equal(ep.timestamps, T0 + 0.1 * np.arange(5))


def test_bad_times_drop_the_tuple_and_split(tmp_path: Path) -> None:
    good = [(T0 + k, T0 + k + 1) for k in range(5)]
    good[2] = (T0 + 3, T0 + 2)  # t_next before t_obs
    _chain(tmp_path / "raw" / "collect_0", good)
    summary = ingest(tmp_path / "raw", tmp_path / "ds", fmt="tuples")
    assert summary.rejected == {"bad_timestamps": 1}
    assert "tuple_002.npz" in summary.rejections[0].file
    assert "t_next" in summary.rejections[0].message
    assert (summary.episodes, summary.transitions) == (2, 4)
    eps = open_dataset(tmp_path / "ds")
    np.testing.assert_array_equal(eps.episode(1).timestamps, T0 + np.arange(3, 6))


def test_tuples_without_times_keep_the_default_clock(tmp_path: Path) -> None:
    _chain(tmp_path / "raw" / "collect_0", [None, None])
    ingest(tmp_path / "raw", tmp_path / "ds", fmt="tuples")
    np.testing.assert_array_equal(open_dataset(tmp_path / "ds").episode(0).timestamps,
                                  [0.0, 1.0, 2.0])
