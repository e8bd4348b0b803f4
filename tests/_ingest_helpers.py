"""Builders shared by the ingest tests: rope states and the rig's tuple files."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dlo_data.actions import ShapeLaw, sample_initial_shape


def rope_state(rng: np.random.Generator, *, radius: float = 0.2) -> np.ndarray:
    """70 segment centres (70, 3) of a random planar rope lying on the table."""
    law = ShapeLaw(center_jitter=0.05)
    nodes = sample_initial_shape(rng, law)
    centres = 0.5 * (nodes[1:] + nodes[:-1])
    return centres.astype(np.float64)


def nudge(state: np.ndarray, rng: np.random.Generator, step: float = 0.01) -> np.ndarray:
    """The rope after a small rigid in-plane move (keeps segment spacing exact)."""
    out = state.copy()
    out[:, :2] += rng.uniform(-step, step, size=2)
    return out


def write_tuple(
    path: Path,
    s_obs: np.ndarray,
    s_next: np.ndarray,
    *,
    link_a: int = -1,
    link_b: int = -1,
    tgt_a: np.ndarray | None = None,
    tgt_b: np.ndarray | None = None,
    mode: str | None = None,
    rc: int = 0,
    exec_a: bool = True,
    exec_b: bool = True,
    rope: str = "blue",
) -> None:
    nan = np.full(3, np.nan)
    if mode is None:
        mode = {(True, True): "bimanual", (True, False): "A", (False, True): "B"}.get(
            (link_a >= 0, link_b >= 0), "A")
    np.savez(
        path, s_obs=s_obs, s_next=s_next,
        tgtA=nan if tgt_a is None else np.asarray(tgt_a, dtype=np.float64),
        tgtB=nan if tgt_b is None else np.asarray(tgt_b, dtype=np.float64),
        linkA=np.int64(link_a), linkB=np.int64(link_b), mode=mode, rc=np.int64(rc),
        execA=np.bool_(exec_a), execB=np.bool_(exec_b), rope=rope,
    )


def write_chain(
    folder: Path, rng: np.random.Generator, n: int, *, start: int = 0, rope: str = "blue",
    state: np.ndarray | None = None,
) -> list[dict]:
    """n chained tuples tuple_{start}..; returns what each commanded (for the assertions)."""
    folder.mkdir(parents=True, exist_ok=True)
    s = rope_state(rng) if state is None else state
    out = []
    for k in range(n):
        s2 = nudge(s, rng)
        hand = k % 3  # 0: A only, 1: B only, 2: both
        la = int(rng.integers(0, 30)) if hand in (0, 2) else -1
        lb = int(rng.integers(40, 70)) if hand in (1, 2) else -1
        da, db = rng.uniform(-0.03, 0.03, size=2), rng.uniform(-0.03, 0.03, size=2)
        ta = None if la < 0 else np.r_[s[la, :2] + da, 0.05]
        tb = None if lb < 0 else np.r_[s[lb, :2] + db, 0.05]
        write_tuple(folder / f"tuple_{start + k:03d}.npz", s, s2, link_a=la, link_b=lb,
                    tgt_a=ta, tgt_b=tb, rope=rope)
        out.append({"s_obs": s, "s_next": s2, "la": la, "lb": lb, "da": da, "db": db})
        s = s2
    return out
