"""Write the small synthetic recordings in `samples/` that `dlo-data ingest` can be tried on.

A newcomer has no robot recording at hand, so the repository ships two tiny ones, one per layout
the README names: a chain of the rig's `tuple_XXX.npz` files (format `tuples`) and a few rendered
RGB-D frames in the `rgbd` folder layout. Both are synthetic: the rope shapes come from the
paper's initial-shape law (`dlo_data.actions`), the moves from its action law (one hand per step),
the images from the project's own renderer (`dlo_data.perception.render`). Nothing here is a real
recording, and the rope's motion is a simple quasi-static rule, not the simulator (no Newton or
GPU needed to regenerate the samples).

Every step is one hand grasping one segment and moving it 5-30 mm in the table plane; the rest
of the rope follows as little as it can while keeping its spacing at exactly 0.01 m and bending as
little as it can (`grasp_and_move`), so the states are plausible, planar (z = rope radius) and pass
the store's checks.

The output is deterministic: a fixed seed, states rounded to 1 nm, zip entries with a fixed date,
PNGs without time stamps. `tests/test_samples.py` regenerates the samples and compares them with
the shipped files; `samples/README.md` is written by hand, not by this script.

    python scripts/make_samples.py [--out samples]
"""

from __future__ import annotations

import argparse
import io
import json
import zipfile
from pathlib import Path

import numpy as np

from dlo_data.actions import ActionLaw, ShapeLaw, sample_actions, sample_initial_shape
from dlo_data.ingest import perceive_frames as pf
from dlo_data.ingest.images import encode_png

SEED = 20240611
SEGMENT_M = 0.01
RADIUS_M = 0.005  # rope radius: centres lie on the table at z = radius
N_TUPLES = 6
N_FRAMES = 4  # rgbd: 4 rest frames, 3 transitions
IMAGE_W, IMAGE_H = 320, 240  # half the D435 preset's 640x480, same field of view
MAX_DRAWS = 100
N_POINTS = 70
BEND_LENGTH = 5.0  # segments: about how far along the rope a move is felt
NEWTON_STEPS = 50
VIEW_HALF_EXTENT_M = np.array([0.30, 0.22])  # |x|, |y| the camera sees with a margin
DECIMALS = 9  # states rounded to 1 nm: the files do not depend on last-bit float differences
ZIP_DATE = (1980, 1, 1, 0, 0, 0)  # fixed entry date: the npz bytes do not depend on the clock
ROPE = "blue"  # the renderer's default scene is a blue rope

# one hand grasps one segment per step; index and |delta| in [5, 30] mm as in the paper's law
SINGLE_HAND_LAW = ActionLaw(p_left=0.5, p_right=0.5, p_both=0.0)


# --- rope states and moves ---------------------------------------------------------------------
def planar_rope(rng: np.random.Generator) -> np.ndarray:
    """(70, 3) float64: the paper's initial-shape law, 0.01 m spacing, flat on the table at
    z = radius, inside the view of the 640x480 D435 preset, ends ordered by table x."""
    law = ShapeLaw()
    while True:
        state = sample_initial_shape(rng, law, n_segments=N_POINTS - 1,  # N_POINTS nodes
                                     segment_length=SEGMENT_M, radius=RADIUS_M)  # = our 70 points
        if np.all(np.abs(state[:, :2]).max(axis=0) <= VIEW_HALF_EXTENT_M):
            break
    if state[0, 0] > state[-1, 0]:
        state = state[::-1].copy()  # perception numbers the points from the end of smaller x
    return np.round(state, DECIMALS)


def _respace(state: np.ndarray, anchor: int) -> np.ndarray:
    """Keep `anchor` and each neighbour's direction; set every spacing to exactly SEGMENT_M."""
    out = state.copy()
    for i in range(anchor + 1, len(state)):
        d = out[i, :2] - out[i - 1, :2]
        out[i, :2] = out[i - 1, :2] + SEGMENT_M * d / np.linalg.norm(d)
    for i in range(anchor - 1, -1, -1):
        d = out[i, :2] - out[i + 1, :2]
        out[i, :2] = out[i + 1, :2] + SEGMENT_M * d / np.linalg.norm(d)
    return out


def grasp_and_move(state: np.ndarray, index: int, delta: np.ndarray) -> np.ndarray:
    """The rope after segment `index` is moved by `delta` (dx, dy) m in the table plane.

    Quasi-static rule: the in-plane displacement u of the points minimises
    sum |u_i|^2 (table friction: move as little as possible) + L^4 sum |u_(i-1) - 2 u_i + u_(i+1)|^2
    (bending: keep the previous shape's curvature), with every neighbour spacing 0.01 m and the
    grasped segment at its target. Solved by Newton steps on the constrained problem (SQP).
    """
    n = len(state)
    p0 = state[:, :2]
    target = p0[index] + np.asarray(delta, dtype=np.float64)
    d2 = np.zeros((n - 2, n))
    r = np.arange(n - 2)
    d2[r, r], d2[r, r + 1], d2[r, r + 2] = 1.0, -2.0, 1.0
    hess = np.kron(np.eye(n) + BEND_LENGTH**4 * (d2.T @ d2), np.eye(2))  # x = (x0, y0, x1, ..)
    n_con = (n - 1) + 2
    seg = np.arange(n - 1)
    p = p0.copy()
    for _ in range(NEWTON_STEPS):
        d = p[1:] - p[:-1]
        resid = np.r_[0.5 * ((d**2).sum(axis=1) - SEGMENT_M**2), p[index] - target]
        jac = np.zeros((n_con, 2 * n))
        for c in range(2):
            jac[seg, 2 * seg + c] = -d[:, c]
            jac[seg, 2 * (seg + 1) + c] = d[:, c]
        jac[n - 1, 2 * index], jac[n, 2 * index + 1] = 1.0, 1.0
        kkt = np.block([[hess, jac.T], [jac, np.zeros((n_con, n_con))]])
        step = np.linalg.solve(kkt, np.r_[-hess @ (p - p0).ravel(), -resid])[: 2 * n]
        p = p + step.reshape(n, 2)
        if np.abs(step).max() < 1e-12:
            break
    out = state.copy()
    out[:, :2] = p
    return np.round(_respace(out, index), DECIMALS)


def _clear_of_itself(state: np.ndarray) -> bool:
    """No two points at least 3 segments apart closer than a rope diameter."""
    d = np.linalg.norm(state[:, None, :2] - state[None, :, :2], axis=-1)
    k = np.arange(len(state))
    far = np.abs(k[:, None] - k[None, :]) >= 3
    return bool((d[far] >= 2 * RADIUS_M).all())


def rollout(rng: np.random.Generator, n_steps: int) -> tuple[list[np.ndarray], list[dict]]:
    """States s_0..s_n and, per step, the hand (0 left / A, 1 right / B), index and delta.

    Actions are drawn one at a time from the paper's action law, one hand per step; a draw
    that would bring the rope into contact with itself is drawn again.
    """
    state = planar_rope(rng)
    states, steps = [state], []
    for t in range(n_steps):
        for _ in range(MAX_DRAWS):
            a = sample_actions(rng, 1, SINGLE_HAND_LAW)
            hand = 0 if a.active[0, 0] else 1
            index = int(a.index[0, hand])
            delta = np.round(a.delta[0, hand].astype(np.float64), DECIMALS)
            nxt = grasp_and_move(state, index, delta)
            if _clear_of_itself(nxt):
                break
        else:
            raise RuntimeError(f"no acceptable move for step {t} in {MAX_DRAWS} draws")
        states.append(nxt)
        steps.append({"hand": hand, "index": index, "delta": delta})
        state = nxt
    return states, steps


# --- deterministic writers ---------------------------------------------------------------------
def write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """An npz file (one deflated .npy entry per key, as np.savez_compressed writes it) whose
    bytes depend only on the arrays: np.savez stamps each entry with the current time."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with zipfile.ZipFile(path, "w") as zf:
        for key, value in arrays.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asanyarray(value), allow_pickle=False)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=ZIP_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, buf.getvalue(), compresslevel=9)


def write_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8", newline="\n")


# --- the two samples ---------------------------------------------------------------------------
def make_tuples(out: Path, rng: np.random.Generator) -> None:
    """samples/tuples/collect_000/tuple_000.npz ...: one chain in the rig's tuple format."""
    states, steps = rollout(rng, N_TUPLES)
    nan3 = np.full(3, np.nan)
    for t, step in enumerate(steps):
        s_obs, s_next = states[t], states[t + 1]
        target = np.r_[s_obs[step["index"], :2] + step["delta"], RADIUS_M]
        a, b = step["hand"] == 0, step["hand"] == 1
        write_npz(out / "tuples" / "collect_000" / f"tuple_{t:03d}.npz", {
            "s_obs": s_obs,
            "s_next": s_next,
            "tgtA": target if a else nan3,
            "tgtB": target if b else nan3,
            "linkA": np.int64(step["index"] if a else -1),
            "linkB": np.int64(step["index"] if b else -1),
            "mode": np.array("A" if a else "B"),
            "rc": np.int64(0),
            "execA": np.bool_(a),
            "execB": np.bool_(b),
            "rope": np.array(ROPE),
            "step": np.int64(t),
        })


def make_rgbd(out: Path, rng: np.random.Generator) -> None:
    """samples/rgbd/episode_000/: rendered rest frames, camera.json, actions.jsonl, times."""
    folder = out / "rgbd" / "episode_000"
    camera = pf.preset_camera("d435", width=IMAGE_W, height=IMAGE_H)
    states, steps = rollout(rng, N_FRAMES - 1)
    (folder / "color").mkdir(parents=True, exist_ok=True)
    (folder / "depth").mkdir(parents=True, exist_ok=True)
    camera.to_json(folder / "camera.json")
    for k, state in enumerate(states):
        color, depth = pf.render_frame(state, camera, seed=SEED + k)
        (folder / "color" / f"{k:06d}.png").write_bytes(encode_png(color, compress_level=9))
        (folder / "depth" / f"{k:06d}.png").write_bytes(encode_png(depth, compress_level=9))
    rows = []
    for t, step in enumerate(steps):
        row: dict[str, object] = {}
        for h, name in enumerate(("left", "right")):
            on = step["hand"] == h
            row[f"{name}_active"] = on
            row[f"{name}_index"] = step["index"] if on else 0
            row[f"{name}_delta"] = [float(x) for x in step["delta"]] if on else [0.0, 0.0]
        row["timestamp"] = 2.0 * t
        rows.append(row)
    write_text(folder / "actions.jsonl", "".join(json.dumps(r) + "\n" for r in rows))
    write_text(folder / "timestamps.txt", "".join(f"{2.0 * k}\n" for k in range(N_FRAMES)))


def make_samples(out: Path) -> None:
    """Write both samples under `out` (the same bytes on every run; samples/README.md is not
    written here, it is kept by hand)."""
    tuples_rng, rgbd_rng = (np.random.default_rng(s) for s in np.random.SeedSequence(SEED).spawn(2))
    make_tuples(out, tuples_rng)
    make_rgbd(out, rgbd_rng)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("samples"),
                        help="folder to write (default: samples/)")
    args = parser.parse_args(argv)
    make_samples(args.out)
    files = sorted(p for p in args.out.rglob("*") if p.is_file())
    total = sum(p.stat().st_size for p in files)
    print(f"wrote {len(files)} files, {total / 1024:.0f} KiB, under {args.out}")


if __name__ == "__main__":
    main()
