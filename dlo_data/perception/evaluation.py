"""Accuracy of the pipeline on rendered frames of random rope states with known truth.

Shared by `benchmarks/perception.py` (>= 200 states) and the CI test (a smaller sample). Cameras
cycle through the D435 and D405 presets looking straight down and a D435 tilted by 20 degrees;
scenes cycle through the renderer's rope/table colour pairs; states include forced self-crossings
and lifted stretches. Errors are per point, order-invariant (min over the two orders).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from dlo_data.perception.camera import CameraModel
from dlo_data.perception.pipeline import Perceiver
from dlo_data.perception.profile import PerceptionProfile
from dlo_data.perception.render import SCENES, Gripper, render
from dlo_data.perception.resample import point_errors
from dlo_data.perception.synthetic import random_rope


def default_cameras() -> list[CameraModel]:
    return [CameraModel.preset("d435"), CameraModel.preset("d405"),
            CameraModel.preset("d435", tilt_deg=20.0)]


@dataclass
class EvaluationReport:
    errors_m: np.ndarray  # (frames, N) per-point errors
    traversed: np.ndarray  # (frames,) bool
    status: list[str]
    crossings: np.ndarray  # (frames,) self-crossings of the true state
    lifted: np.ndarray  # (frames,) bool
    cpu_seconds: np.ndarray  # (frames,) process CPU time of perceive()
    camera: list[str] = field(default_factory=list)

    @property
    def n(self) -> int:
        return len(self.traversed)

    def median_mm(self) -> float:
        return float(np.median(self.errors_m) * 1000)

    def p95_mm(self) -> float:
        return float(np.percentile(self.errors_m, 95) * 1000)

    def traversal_rate(self) -> float:
        return float(self.traversed.mean())

    def frames_per_cpu_second(self) -> float:
        return float(self.n / self.cpu_seconds.sum())

    def summary(self) -> str:
        st = {s: self.status.count(s) for s in ("ok", "warn", "fail")}
        kept = np.array([s != "fail" for s in self.status])
        flagged = ""
        if st["fail"] and kept.any():
            e = self.errors_m[kept] * 1000
            flagged = (f"; frames not marked fail: median {np.median(e):.2f} mm, p95 "
                       f"{np.percentile(e, 95):.2f} mm")
        return (f"frames {self.n} (with self-crossings {int((self.crossings > 0).sum())}, lifted "
                f"{int(self.lifted.sum())}): median {self.median_mm():.2f} mm, p95 "
                f"{self.p95_mm():.2f} mm, max {self.errors_m.max() * 1000:.1f} mm, traversal "
                f"{self.traversal_rate():.1%}, status {st}, "
                f"{self.frames_per_cpu_second():.1f} frames/s per core{flagged}")


def evaluate(
    n: int = 200,
    seed: int = 0,
    profile: PerceptionProfile | str = "default",
    cameras: list[CameraModel] | None = None,
    gripper_share: float = 0.0,
    single_thread: bool = True,
) -> EvaluationReport:
    """Render n random states, perceive them, compare with the truth."""
    cameras = cameras or default_cameras()
    scenes = list(SCENES.values())
    rng = np.random.default_rng(seed)
    perceiver = Perceiver(profile)
    if single_thread:
        from dlo_data.perception._deps import require

        require("cv2", "opencv-python-headless").setNumThreads(1)
    errs, trav, status, cross, lifted, cpu, cams = [], [], [], [], [], [], []
    for k in range(n):
        cam = cameras[k % len(cameras)]
        rope = random_rope(rng)
        grippers: tuple[Gripper, ...] = ()
        if rope.lifted_index is not None and rng.random() < gripper_share:
            grippers = (Gripper(tuple(rope.state[rope.lifted_index]), yaw=rng.uniform(0, np.pi)),)
        frame = render(rope.state, cam, scenes[k % len(scenes)], grippers=grippers,
                       seed=int(rng.integers(1 << 31)))
        t0 = time.process_time()
        res = perceiver.perceive(frame.color, frame.depth, cam, frame=k)
        cpu.append(time.process_time() - t0)
        errs.append(point_errors(res.points.astype(np.float64), rope.state.astype(np.float64)))
        trav.append(res.quality.traversed)
        status.append(res.quality.status)
        cross.append(rope.crossings)
        lifted.append(rope.lifted_index is not None)
        cams.append(cam.name)
    return EvaluationReport(np.asarray(errs), np.asarray(trav), status, np.asarray(cross),
                            np.asarray(lifted), np.asarray(cpu), cams)


@dataclass
class RobustnessReport:
    """Per-frame outcome on the robustness set (robustness.py) against the issue-22 goals."""

    errors_m: np.ndarray  # (frames, N) per-point errors, order-invariant
    status: list[str]
    reasons: list[str]
    cpu_seconds: np.ndarray
    tags: list[dict]
    quality: list[dict] = field(default_factory=list)  # FrameQuality.to_dict() per frame
    upper: list[np.ndarray] = field(default_factory=list)  # per frame: truth indices of the
    # upper strand within 2 points of a self-crossing (issue 22, point 3)

    @property
    def n(self) -> int:
        return len(self.status)

    def end_to_end(self) -> np.ndarray:
        """Frames whose every point is within 20 mm of the truth."""
        return self.errors_m.max(axis=1) <= 0.020

    def stored_wrong(self) -> np.ndarray:
        """Frames ingest would store (ok or warn) although a point is > 20 mm off."""
        kept = np.array([s != "fail" for s in self.status])
        return kept & ~self.end_to_end()

    def stored_right(self) -> np.ndarray:
        """Frames stored (ok or warn) with every point within 20 mm: traversal as a user of
        the dataset sees it, a rejected frame counted against it."""
        kept = np.array([s != "fail" for s in self.status])
        return kept & self.end_to_end()

    def table(self, select: np.ndarray | None = None) -> dict[str, float]:
        sel = np.ones(self.n, bool) if select is None else select
        e = self.errors_m[sel] * 1000
        st = [s for s, k in zip(self.status, sel) if k]
        return {"frames": int(sel.sum()), "median_mm": float(np.median(e)),
                "p95_mm": float(np.percentile(e, 95)),
                "traversed": float(self.end_to_end()[sel].mean()),
                "stored_right": float(self.stored_right()[sel].mean()),
                "stored_wrong": int(self.stored_wrong()[sel].sum()),
                "ok": st.count("ok"), "warn": st.count("warn"), "fail": st.count("fail"),
                "fps_per_core": float(sel.sum() / self.cpu_seconds[sel].sum()),
                "max_cpu_s": float(self.cpu_seconds[sel].max()),
                "max_wall_s": float(max(q["seconds"] for q, k in zip(self.quality, sel) if k)),
                **self.crossing_table(sel)}

    def crossing_table(self, select: np.ndarray) -> dict[str, float]:
        """Errors of the upper strand at self-crossings, on frames traversed end to end."""
        ok = self.end_to_end()
        errs = [self.errors_m[i][self.upper[i]] for i in np.flatnonzero(select & ok)
                if i < len(self.upper) and len(self.upper[i])]
        if not errs:
            return {"upper_median_mm": float("nan"), "upper_p95_mm": float("nan")}
        e = np.concatenate(errs) * 1000
        return {"upper_median_mm": float(np.median(e)), "upper_p95_mm": float(np.percentile(e, 95))}


def evaluate_robustness(n: int = 200, seed: int = 0,
                        profile: PerceptionProfile | str = "default",
                        source: str = "robustness") -> RobustnessReport:
    """Perceive n frames of the robustness set (`source` "crossings": the crossing set,
    `robustness.crossing_frames`) with one thread; compare with the truth."""
    from dlo_data.perception._deps import require
    from dlo_data.perception.robustness import crossing_frames, robustness_frames

    require("cv2", "opencv-python-headless").setNumThreads(1)
    perceiver = Perceiver(profile)
    errs, status, reasons, cpu, tags, quality, upper = [], [], [], [], [], [], []
    frames = crossing_frames if source == "crossings" else robustness_frames
    for k, rf in enumerate(frames(n, seed)):
        t0 = time.process_time()
        res = perceiver.perceive(rf.frame.color, rf.frame.depth, rf.camera, frame=k)
        cpu.append(time.process_time() - t0)
        pts = res.points.astype(np.float64)
        if not np.all(np.isfinite(pts)):
            pts = np.zeros_like(pts)  # no state (time budget): as wrong as it gets
        errs.append(point_errors(pts, rf.rope.state.astype(np.float64)))
        status.append(res.quality.status)
        reasons.append(res.quality.reason)
        quality.append(res.quality.to_dict())
        tags.append({**rf.tags, "crossings": rf.rope.crossings})
        upper.append(upper_strand_points(rf.rope.state))
    return RobustnessReport(np.asarray(errs), status, reasons, np.asarray(cpu), tags, quality,
                            upper)


def upper_strand_points(state: np.ndarray, reach: int = 2) -> np.ndarray:
    """Indices of the points of the upper strand within `reach` points of each self-crossing."""
    from dlo_data.perception.synthetic import _segment_crossings

    p = np.asarray(state, np.float64)
    out: set[int] = set()
    for i, j, ti, tj in _segment_crossings(p[:, :2]):
        zi = p[i, 2] + ti * (p[i + 1, 2] - p[i, 2])
        zj = p[j, 2] + tj * (p[j + 1, 2] - p[j, 2])
        top = i if zi > zj else j
        out.update(range(max(top - reach + 1, 0), min(top + reach + 1, len(p))))
    return np.asarray(sorted(out), dtype=int)


@dataclass
class SequenceReport:
    """Robustness recordings perceived frame by frame and as tracked sequences (tracking.py)."""

    errors_m: dict[str, np.ndarray]  # mode -> (frames, N) errors vs the recording's state
    status: dict[str, list[str]]
    flips: dict[str, int]  # end-order changes between consecutive kept frames of a recording
    bad: np.ndarray  # (frames,) bool: frame shows another lay (must not be stored)
    cpu_seconds: dict[str, float]
    counts: dict[str, int]  # the tracker's tallies
    recordings: int = 0

    def table(self, mode: str) -> dict[str, float]:
        e = self.errors_m[mode]
        kept = np.array([s != "fail" for s in self.status[mode]])
        good = ~self.bad
        end_to_end = e.max(axis=1) <= 0.020
        return {"frames": int(len(e)), "median_mm": float(np.median(e[good]) * 1000),
                "p95_mm": float(np.percentile(e[good], 95) * 1000),
                "traversed": float((end_to_end & kept)[good].mean()),
                "stored_wrong": int((kept & ~end_to_end).sum()),
                "bad_stored": int((kept & self.bad).sum()), "bad_frames": int(self.bad.sum()),
                "good_failed": int((~kept & good).sum()), "end_order_flips": self.flips[mode],
                "fps_per_core": float(len(e) / self.cpu_seconds[mode])}


def evaluate_sequences(n: int = 40, length: int = 5, seed: int = 0,
                       profile: PerceptionProfile | str = "default",
                       source: str = "robustness") -> SequenceReport:
    """n robustness recordings (robustness.robustness_sequences), each frame perceived alone
    (`per_frame`) and through a Tracker (`tracked`, the actions' true moves as the bound);
    `source` "crossings" starts the recordings from the crossing set."""
    from dlo_data.perception._deps import require
    from dlo_data.perception.robustness import robustness_sequences
    from dlo_data.perception.tracking import Tracker

    require("cv2", "opencv-python-headless").setNumThreads(1)
    perceiver = Perceiver(profile)
    modes = ("per_frame", "tracked")
    errs: dict[str, list] = {m: [] for m in modes}
    status: dict[str, list[str]] = {m: [] for m in modes}
    flips = dict.fromkeys(modes, 0)
    cpu = dict.fromkeys(modes, 0.0)
    bad: list[bool] = []
    counts: dict[str, int] = {}
    recordings = 0
    for seq in robustness_sequences(n, length, seed, source=source):
        recordings += 1
        tracker = Tracker(perceiver, max_step_m=0.05)
        last_order: dict[str, int | None] = dict.fromkeys(modes, None)
        since = 0.0
        for k, rf in enumerate(seq.frames):
            truth = seq.truth[k]
            since += seq.moved_m[k]
            for mode in modes:
                t0 = time.process_time()
                if mode == "per_frame":
                    res = perceiver.perceive(rf.frame.color, rf.frame.depth, rf.camera, frame=k)
                else:
                    res = tracker.perceive(rf.frame.color, rf.frame.depth, rf.camera, frame=k,
                                           moved_m=since if tracker.frame is not None else None)
                cpu[mode] += time.process_time() - t0
                pts = res.points.astype(np.float64)
                if not np.all(np.isfinite(pts)):
                    pts = np.zeros_like(pts)
                errs[mode].append(point_errors(pts, truth))
                status[mode].append(res.quality.status)
                if res.quality.status != "fail" and k not in seq.bad:
                    order = int(np.linalg.norm(pts - truth, axis=1).mean()
                                > np.linalg.norm(pts[::-1] - truth, axis=1).mean())
                    if last_order[mode] is not None and order != last_order[mode]:
                        flips[mode] += 1
                    last_order[mode] = order
                if mode == "tracked" and res.quality.status != "fail":
                    since = 0.0 if tracker.frame == k else since
            bad.append(k in seq.bad)
        for key, v in tracker.counts.items():
            counts[key] = counts.get(key, 0) + int(v)
    return SequenceReport({m: np.asarray(errs[m]) for m in modes}, status, flips,
                          np.asarray(bad), cpu, counts, recordings)
