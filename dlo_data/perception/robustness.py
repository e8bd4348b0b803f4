"""The robustness set: rendered RGB-D frames unlike the ones perception was tuned on.

Issue 22 found perception tuned on the renderer's mild scenes failing on strong wood grain, tinted
tables, uneven light and other camera poses. This set draws every frame's scene and camera at
random from wider ranges (docs/ingest.md, 'Perception', lists them):

- table: wood (oak, walnut, cherry), tinted (grey-blue, green) or plain, grain lines darkening
  by 0-65 % (half of the frames >= 0.35: strong grain, dark lines a rope's width and longer);
- light: tint +/-8 % per channel, a linear gradient of +/-10 % across the image in any direction;
- camera: D405 at 0.45-0.60 m or D435 at 0.65-0.80 m, tilted 0-15 deg, z^2 depth noise of the
  preset (the rope always fully in view);
- rope: blue, white, red or black (never within 25 CIE Lab units of the table, as a rig would
  choose), 40 % forced self-crossings resting on the rope, 30 % lifted stretches.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from dlo_data.perception.camera import CameraModel
from dlo_data.perception.render import RenderedFrame, Scene, render
from dlo_data.perception.synthetic import SyntheticRope, random_rope

ROPES = {"blue": (0.05, 0.12, 0.45), "white": (0.80, 0.80, 0.78), "red": (0.55, 0.06, 0.05),
         "black": (0.04, 0.04, 0.04)}
TABLES = {"oak": (0.62, 0.45, 0.28), "walnut": (0.30, 0.19, 0.11), "cherry": (0.55, 0.28, 0.18),
          "grey_blue": (0.50, 0.55, 0.62), "green": (0.40, 0.52, 0.38),
          "beige": (0.72, 0.70, 0.66)}
WOOD = ("oak", "walnut", "cherry")


@dataclass
class RobustFrame:
    frame: RenderedFrame
    rope: SyntheticRope
    camera: CameraModel
    scene: Scene
    tags: dict  # table, rope colour, grain, camera: what the frame was drawn with


def _lab(rgb_linear) -> np.ndarray:
    import cv2

    lin = np.clip(np.asarray(rgb_linear, dtype=np.float64), 0, 1)
    srgb = np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * lin ** (1 / 2.4) - 0.055)
    px = np.uint8([[np.round(srgb * 255)]])
    return cv2.cvtColor(px, cv2.COLOR_RGB2LAB)[0, 0].astype(np.float64)


def _camera(rng: np.random.Generator, state: np.ndarray) -> CameraModel | None:
    for _ in range(20):
        if rng.random() < 0.5:
            cam = CameraModel.preset("d405", height_m=float(rng.uniform(0.45, 0.60)),
                                     tilt_deg=float(rng.uniform(0, 15)))
        else:
            cam = CameraModel.preset("d435", height_m=float(rng.uniform(0.65, 0.80)),
                                     tilt_deg=float(rng.uniform(0, 15)))
        if _in_view(cam, state):
            return cam
    return None


def _in_view(cam: CameraModel, state: np.ndarray, margin: float = 12) -> bool:
    uv, _ = cam.project(state)
    return bool((uv > margin).all() and (uv[:, 0] < cam.width - margin).all()
                and (uv[:, 1] < cam.height - margin).all())


def robustness_frames(n: int, seed: int = 0, camera: CameraModel | None = None
                      ) -> Iterator[RobustFrame]:
    """n frames of the robustness set (deterministic for a seed); `camera` fixes the camera
    (one recording's frames), otherwise each frame draws its own."""
    rng = np.random.default_rng(seed)
    made = 0
    while made < n:
        rope = random_rope(rng)
        if camera is not None:
            cam = camera if _in_view(camera, rope.state.astype(np.float64)) else None
        else:
            cam = _camera(rng, rope.state.astype(np.float64))
        if cam is None:
            continue
        rope_name = str(rng.choice(list(ROPES)))
        table_name = str(rng.choice(list(TABLES)))
        if np.linalg.norm(_lab(ROPES[rope_name]) - _lab(TABLES[table_name])) < 25:
            continue
        yield _robust_frame(rng, rope, cam, rope_name, table_name)
        made += 1


def _robust_frame(rng: np.random.Generator, rope: SyntheticRope, cam: CameraModel,
                  rope_name: str, table_name: str, strong: bool | None = None) -> RobustFrame:
    """A rope rendered on a random table of that name: grain, light, texture drawn here
    (`strong` None: strong grain half of the time)."""
    strong_draw = rng.random() < 0.5
    strong = strong_draw if strong is None else strong
    grain = float(rng.uniform(0.35, 0.65) if strong else rng.uniform(0.0, 0.35))
    if table_name not in WOOD:
        grain *= 0.5
    scene = Scene(
        rope_color=ROPES[rope_name], table_color=TABLES[table_name],
        table_texture=float(rng.uniform(0.04, 0.12)), grain=grain,
        grain_period_m=float(rng.uniform(0.006, 0.02)),
        grain_angle=float(rng.uniform(0, np.pi)),
        light_tint=tuple(float(v) for v in rng.uniform(0.92, 1.08, 3)),
        light_gradient=float(rng.uniform(-0.1, 0.1)),
        gradient_angle=float(rng.uniform(0, 2 * np.pi)),
        texture_seed=int(rng.integers(1 << 16)),
    )
    frame = render(rope.state, cam, scene, seed=int(rng.integers(1 << 31)))
    tags = {"rope": rope_name, "table": table_name, "grain": grain, "strong_grain": strong
            and table_name in WOOD, "camera": cam.name}
    return RobustFrame(frame, rope, cam, scene, tags)


def contrast(rope_name: str, table_name: str) -> float:
    """CIE Lab distance of a rope colour from a table colour (the set keeps >= 25)."""
    return float(np.linalg.norm(_lab(ROPES[rope_name]) - _lab(TABLES[table_name])))


CROSSING_COUNTS = (0, 1, 1, 2, 2, 2, 3, 3, 3, 3)  # 90 % of the frames cross, 2-3 in 70 %


def crossing_frames(n: int, seed: int = 0, camera: CameraModel | None = None
                    ) -> Iterator[RobustFrame]:
    """The harder set of issue 37, where the first robustness set failed: 0-3 self-crossings
    a frame (`CROSSING_COUNTS`), shallow to steep and some next to a rope end
    (`random_rope(crossings=)`), a third of the ropes of low contrast (the rope-table pairs
    25-45 Lab units apart, the closest the set allows) on strong grain; scenes and cameras as
    in `robustness_frames`. Tags add `crossings`, `crossing_deg`, `crossing_end_m` and
    `low_contrast`."""
    rng = np.random.default_rng(seed + 104729)
    pairs = [(r, t) for r in ROPES for t in TABLES if contrast(r, t) >= 25]
    low = [pt for pt in pairs if contrast(*pt) < 45]
    made = 0
    while made < n:
        k = int(rng.choice(CROSSING_COUNTS))
        try:
            rope = random_rope(rng, crossings=k, lift=bool(rng.random() < 0.2))
        except RuntimeError:
            continue
        cam = (camera if _in_view(camera, rope.state.astype(np.float64)) else None) \
            if camera is not None else _camera(rng, rope.state.astype(np.float64))
        if cam is None:
            continue
        weak = bool(rng.random() < 1 / 3) and bool(low)
        choice = low if weak else pairs
        rope_name, table_name = choice[int(rng.integers(len(choice)))]
        rf = _robust_frame(rng, rope, cam, rope_name, table_name, strong=True if weak else None)
        rf.tags.update(crossings=rope.crossings, low_contrast=weak,
                       crossing_deg=rope.info.get("crossing_deg", []),
                       crossing_end_m=rope.info.get("crossing_end_m", []))
        yield rf
        made += 1


@dataclass
class RobustSequence:
    """One recording of robustness frames: a rope moved between rest frames, same scene and
    camera; `bad` frames show another lay of a rope (a trace that looks right on its own but is
    not the recording's state: the case only agreement with the previous frame can catch)."""

    frames: list[RobustFrame]
    truth: list[np.ndarray]  # (N, 3) the recording's state at each frame, one end order
    bad: list[int]
    moved_m: list[float]  # largest point move from the frame before (0 for the first frame)


def _moved(state: np.ndarray, rng: np.random.Generator, shift_m: float, turn_deg: float
           ) -> np.ndarray:
    """The state after a rigid in-plane move (a push; spacing and crossings unchanged)."""
    a = np.radians(rng.uniform(-turn_deg, turn_deg))
    c, s = np.cos(a), np.sin(a)
    out = state.astype(np.float64).copy()
    centre = out[:, :2].mean(axis=0)
    out[:, :2] = (out[:, :2] - centre) @ np.array([[c, s], [-s, c]]) + centre \
        + rng.uniform(-shift_m, shift_m, 2)
    return out


def turned(state: np.ndarray, deg: float) -> np.ndarray:
    """The state turned by `deg` about its centre, in the table plane."""
    a = np.radians(deg)
    out = np.asarray(state, np.float64).copy()
    centre = out[:, :2].mean(axis=0)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    out[:, :2] = (out[:, :2] - centre) @ rot.T + centre
    return out


def robustness_sequences(n: int, length: int = 5, seed: int = 0, bad_share: float = 0.25,
                         shift_m: float = 0.015, turn_deg: float = 8.0,
                         camera: CameraModel | None = None,
                         source: str = "robustness") -> Iterator[RobustSequence]:
    """n recordings of `length` frames: the first frame is a robustness frame, each next one
    the rope pushed (shift up to `shift_m`, turn up to `turn_deg` about its centre) and rendered
    in the same scene; in a `bad_share` of recordings one later frame shows another lay (a new
    random rope turned 30-150 deg: as wrong as a trace of a stripe or of a second rope).
    `camera` fixes the camera of every recording; `source` "crossings" starts each
    recording from a `crossing_frames` frame instead."""
    rng = np.random.default_rng(seed + 7919)
    firsts = crossing_frames if source == "crossings" else robustness_frames
    for first in firsts(n, seed, camera=camera):
        frames, truth, moved = [first], [first.rope.state.astype(np.float64)], [0.0]
        bad: list[int] = []
        bad_at = int(rng.integers(1, length)) if length > 1 and rng.random() < bad_share else -1
        for k in range(1, length):
            state = truth[-1]
            for _ in range(20):
                nxt = _moved(truth[-1], rng, shift_m, turn_deg)
                if _in_view(first.camera, nxt):
                    state = nxt
                    break
            shown = state
            if k == bad_at:  # another lay, turned away from the rope's: a plain wrong trace
                for _ in range(20):
                    other = _moved(random_rope(rng).state, rng, 0.0, 0.0)
                    other = turned(other, float(rng.uniform(30, 150)))
                    if _in_view(first.camera, other):
                        shown = other
                        bad.append(k)
                        break
            frame = render(shown.astype(np.float32), first.camera, first.scene,
                           seed=int(rng.integers(1 << 31)))
            rope = SyntheticRope(shown.astype(np.float32), first.rope.crossings, None)
            frames.append(RobustFrame(frame, rope, first.camera, first.scene, first.tags))
            moved.append(float(np.linalg.norm(state - truth[-1], axis=1).max()))
            truth.append(state)
        yield RobustSequence(frames, truth, bad, moved)
