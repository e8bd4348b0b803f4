"""The three kinds of other labs' rope data of issue 35's 'Done when', small, built as a user of
another lab would bring them in (no converter): a 70-link MuJoCo rope (states + [link, dx, dy,
dz] actions, 3D moves, a `states` npz and a hook), a motion-capture chain with a fixed end
(13 markers in mm, Unix times, resampled) and Obi feature points + two end-effector poses
(`from_arrays` and a hook); then one release of all three. Shared by
tests/test_other_labs_end_to_end.py (HF, pandas) and tests/test_other_labs_lerobot.py
(LeRobot 0.7.1)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from _ingest_helpers import rope_state

from dlo_data.ingest import from_arrays, ingest
from dlo_data.ingest.rope_profile import RopeProfile
from dlo_data.release.build import ReleaseOptions, build_release

T0 = 1766390400.0  # the motion capture's clock: absolute Unix seconds
KINDS = {"mujoco": 8, "mocap": 7, "obi": 6}  # kind -> transitions it ingests to

HOOKS = '''
import numpy as np

def mujoco(fields, state):
    """[link, dx, dy, dz] of one gripper: a 3D move, of which the schema keeps the plane."""
    a = np.asarray(fields["action"])
    return {"left_active": True, "left_index": int(a[0]), "left_delta": [a[1], a[2]]}

def obi(fields, state):
    """Two end-effector poses (x, y, z, qx, qy, qz, qw): the nearest point to each hand."""
    poses = np.asarray(fields["action"]).reshape(2, 7)
    now, nxt = np.asarray(fields["points"]), np.asarray(fields["points_next"])  # 10 points, m
    out = {}
    for h, name in enumerate(("left", "right")):
        i = int(np.argmin(np.linalg.norm(state[:, :2] - poses[h, :2], axis=1)))
        k = int(np.argmin(np.linalg.norm(now[:, :2] - poses[h, :2], axis=1)))
        out[f"{name}_active"] = True
        out[f"{name}_index"] = i
        out[f"{name}_delta"] = (nxt[k, :2] - now[k, :2]).tolist()
    return out
'''


def mocap_times(n: int = 8) -> np.ndarray:
    """The motion capture's own clock (Unix seconds, 100 Hz)."""
    return T0 + 0.01 * np.arange(n)


def _walk(n: int, seed: int, points: int = 70) -> np.ndarray:
    rng = np.random.default_rng(seed)
    s = rope_state(rng)
    out = [s]
    for _ in range(n - 1):
        s = s.copy()
        s[:, :2] += rng.uniform(-0.005, 0.005, size=2)
        out.append(s)
    st = np.stack(out)
    return st[:, np.linspace(0, 69, points).round().astype(int)] if points != 70 else st


def _markers(frames: int) -> np.ndarray:
    """13 markers (mm) of a 600 mm chain, the first fixed at the origin, the far end pulled
    back and forth (the first 8 frames: 2 mm, 1 mm a frame, as the small test had them)."""
    n = 13
    mk = np.stack([np.linspace(0, 600.0, n), np.zeros(n), np.full(n, 5.0)], axis=1)
    k = np.arange(frames, dtype=np.float64)
    pull = np.where(k < 8, k, 7 + 8 * np.sin((k - 7) / 8))  # bounded pull for long takes
    return np.stack([mk + np.outer(np.linspace(0, 1, n), [2.0 * p, 1.0 * p, 0]) for p in pull])


def make_three(base: Path, steps: dict[str, int] | None = None, *,
               figures: bool = True) -> dict[str, Path]:
    """Ingest the three kinds under `base` and release them (with figures) to `base / "REL"`;
    the release's wall time is written to `base / "release_s"`. `steps` sets each kind's
    transitions (default `KINDS`: a few; issue 35's own files had 4,297 MuJoCo steps, takes of
    500 frames and 6,000-step Obi recordings)."""
    steps = {**KINDS, **(steps or {})}
    (base / "hooks.py").write_text(HOOKS)
    # 1. a 70-link MuJoCo rope: states + [link, dx, dy, dz] actions, 3D moves
    t = steps["mujoco"]
    st = _walk(t + 1, 1)
    ctrl = np.column_stack([np.full(t, 20.0), np.full(t, 0.004), np.full(t, -0.002),
                            np.full(t, 0.03)])
    np.savez(base / "mujoco.npz", qpos=st, ctrl=ctrl)
    ingest(base / "mujoco.npz", base / "mujoco", fmt="states", profile=RopeProfile(
        source="sim", states_key="qpos", actions_key="ctrl", measured_by="simulation",
        action_hook=f"{base / 'hooks.py'}:mujoco"))
    # 2. motion capture: 13 markers in mm, one end fixed, the far end pulled; times in Unix s
    t = steps["mocap"]
    markers = _markers(t + 1)
    target = np.full((t, 2, 3), np.nan)
    target[:, 0] = markers[1:, 12] + [0.0, 0.0, 40.0]  # the hand 40 mm above where it goes
    np.savez(base / "mocap.npz", states=markers, active=np.array([[True, False]] * t),
             index=np.array([[12, -1]] * t), target=target, timestamps=mocap_times(t + 1))
    ingest(base / "mocap.npz", base / "mocap", fmt="states", profile=RopeProfile(
        units="mm", resample=True, segment_length=0.6 / 69, spacing_tolerance=0.2,
        measured_by="motion-capture"))
    # 3. Obi rows: length, 10 feature points, two end-effector poses, straight from Python
    t = steps["obi"]
    pts = _walk(t + 1, 3, points=10)
    poses = np.concatenate([np.c_[pts[:, 2], np.zeros((t + 1, 3)), np.ones(t + 1)],
                            np.c_[pts[:, 7], np.zeros((t + 1, 3)), np.ones(t + 1)]], axis=1)
    from_arrays(base / "obi", pts, actions=poses, name="obi_run", source="sim", resample=True,
                segment_length=float(np.linalg.norm(np.diff(pts[0], axis=0), axis=1).sum()
                                     / 69), states_key="points",
                measured_by="simulation", action_hook=f"{base / 'hooks.py'}:obi")
    start = time.perf_counter()
    build_release([base / "mujoco", base / "mocap", base / "obi"], base / "REL",
                  ReleaseOptions(name="labs", mcap=False, jobs=1, figures=figures))
    (base / "release_s").write_text(str(time.perf_counter() - start))
    return {"base": base, "mujoco": base / "mujoco", "mocap": base / "mocap",
            "obi": base / "obi", "rel": base / "REL"}
