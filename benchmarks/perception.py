"""Perception accuracy and speed against the project's goals, on two rendered sets.

Success criteria, checked at the end of each set:
  median per-point error <= 2 mm, 95th percentile <= 5 mm (order-invariant), >= 97 % of frames
  traversed end to end (every point within 20 mm; the frame sets also print "stored within
  20 mm", which counts a rejected frame against it), 0 frames stored (ok or warn) with a point
  > 20 mm off; speed >= 30 frames/s per core at 640x480 (process CPU time, OpenCV on one thread),
  for perceive() alone and through `dlo-data ingest` (PNG decoding, checks, store writing).

Sets:
  renderer    the project's own renderer scenes (evaluation.evaluate: D435/D405, a 20 deg tilt)
  robustness  unseen-style frames (perception/robustness.py, docs/ingest.md 'Perception'):
              strong wood grain, tinted tables, +/-10 % light gradients, D405/D435 at
              0.45-0.80 m tilted 0-15 deg, 40 % self-crossings, z^2 depth noise
  sequences   robustness recordings of 5 frames (a pushed rope, a quarter with one frame of
              another lay), per frame and tracked: tracking must not regress and must keep
              wrong frames out and the end order fixed
  crossings   the harder set of issue 37 (robustness.crossing_frames): 0-3 self-crossings a
              frame (90 % cross), shallow to steep, near the ends, a third low-contrast ropes
              on strong grain; `crossing-sequences`: recordings of it, per frame and tracked

    python benchmarks/perception.py [--frames 200] [--seed 0] [--recordings 40]
                                    [--set both|renderer|robustness|sequences|crossings|
                                           crossing-sequences|all]
                                    [--ingest-frames 100] [--runs 1] [--through-ingest]
                                    [--png-writer pillow|opencv]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

GOALS = {"median_mm": 2.0, "p95_mm": 5.0, "traversed": 0.97, "stored_wrong": 0,
         "fps_per_core": 30.0}


def _verdict(row: dict) -> str:
    acc = (row["median_mm"] <= GOALS["median_mm"] and row["p95_mm"] <= GOALS["p95_mm"]
           and row["traversed"] >= GOALS["traversed"] and row["stored_wrong"] == 0)
    fast = row["fps_per_core"] >= GOALS["fps_per_core"]
    return f"accuracy {'MET' if acc else 'NOT MET'}, speed {'MET' if fast else 'NOT MET'}"


def _print_row(name: str, row: dict) -> None:
    extra = ""
    if "max_cpu_s" in row:
        extra = (f"  max {row['max_cpu_s']:.2f} s CPU / {row['max_wall_s']:.2f} s wall a frame"
                 f"  upper strand at crossings median {row['upper_median_mm']:.2f} / p95 "
                 f"{row['upper_p95_mm']:.2f} mm")
    if "stored_right" in row:
        extra = f"  stored within 20 mm {row['stored_right']:6.1%}" + extra
    print(f"  {name:>22}: frames {row['frames']:4d}  median {row['median_mm']:5.2f} mm  "
          f"p95 {row['p95_mm']:6.2f} mm  traversed {row['traversed']:6.1%}  stored >20 mm off "
          f"{row['stored_wrong']}  ok/warn/fail {row['ok']}/{row['warn']}/{row['fail']}  "
          f"{row['fps_per_core']:5.1f} frames/s/core{extra}")


def run_sequences(n: int, seed: int, source: str = "robustness") -> dict:
    """Robustness recordings (5 frames, a pushed rope; a quarter with one frame of another
    lay) perceived frame by frame and tracked (perception/tracking.py); `source` "crossings":
    recordings of the crossing set."""
    from dlo_data.perception.evaluation import evaluate_sequences

    t = time.time()
    r = evaluate_sequences(n, 5, seed, source=source)
    print(f"[{source} sequences] {r.recordings} recordings of 5 frames, "
          f"{time.time() - t:.0f} s wall incl. rendering; tracker: {r.counts}")
    for mode in ("per_frame", "tracked"):
        row = r.table(mode)
        print(f"  {mode:>9}: median {row['median_mm']:.2f} mm, p95 {row['p95_mm']:.2f} mm, "
              f"traversed {row['traversed']:.1%}, stored > 20 mm off {row['stored_wrong']} "
              f"(of them frames of another lay {row['bad_stored']} of {row['bad_frames']}), "
              f"good frames failed {row['good_failed']}, end-order flips "
              f"{row['end_order_flips']}, {row['fps_per_core']:.1f} frames/s/core")
    return r.table("tracked")


def run_robustness(n: int, seed: int, source: str = "robustness") -> dict:
    """One of the two frame sets, with the table by crossing count (issue 37)."""
    from dlo_data.perception.evaluation import evaluate_robustness

    t = time.time()
    r = evaluate_robustness(n, seed, source=source)
    name = "crossing set" if source == "crossings" else "robustness set"
    print(f"[{name}] {n} frames, {time.time() - t:.0f} s wall incl. rendering")
    tags = r.tags
    total = r.table()
    _print_row("all", total)
    rows = [
        ("strong wood grain", [t["strong_grain"] for t in tags]),
        ("mild / plain tables", [not t["strong_grain"] for t in tags]),
        ("with self-crossings", [t["crossings"] > 0 for t in tags]),
        ("no crossing", [t["crossings"] == 0 for t in tags]),
        ("1 crossing", [t["crossings"] == 1 for t in tags]),
        ("2 crossings", [t["crossings"] == 2 for t in tags]),
        ("3+ crossings", [t["crossings"] >= 3 for t in tags]),
        ("D405 0.45-0.60 m", [t["camera"].startswith("d405") for t in tags]),
        ("D435 0.65-0.80 m", [t["camera"].startswith("d435") for t in tags]),
    ]
    if source == "crossings":
        rows += [
            ("a crossing < 30 deg", [min(t["crossing_deg"], default=90) < 30 for t in tags]),
            ("a crossing < 60 mm of an end",
             [min(t["crossing_end_m"], default=1) < 0.06 for t in tags]),
            ("low contrast, strong grain", [t["low_contrast"] for t in tags]),
        ]
    for name, sel in rows:
        sel = np.asarray(sel)
        if sel.any():
            _print_row(name, r.table(sel))
    for i in np.flatnonzero(~r.end_to_end()):
        t = tags[i]
        print(f"    frame {i}: {r.status[i]}, max error {r.errors_m[i].max() * 1000:.0f} mm, "
              f"{t['rope']} rope on {t['table']} (grain {t['grain']:.2f}), {t['camera']}: "
              f"{r.reasons[i][:90]}")
    print(f"  goals: {_verdict(total)}")
    crossing = np.asarray([t["crossings"] > 0 for t in tags])
    if crossing.any():  # issue 37: the goals hold on the crossing frames too
        print(f"  goals on the {int(crossing.sum())} crossing frames: "
              f"{_verdict(r.table(crossing))}")
    return total


def run_renderer(n: int, seed: int) -> dict:
    from dlo_data.perception.evaluation import evaluate

    t = time.time()
    r = evaluate(n, seed=seed)
    print(f"[renderer set] {r.summary()}  ({time.time() - t:.0f} s wall incl. rendering)")
    e = r.errors_m
    kept = np.array([s != "fail" for s in r.status])
    end_to_end = e.max(axis=1) <= 0.020
    row = {"frames": r.n, "median_mm": r.median_mm(), "p95_mm": r.p95_mm(),
           "traversed": float(end_to_end.mean()), "stored_wrong": int((kept & ~end_to_end).sum()),
           "ok": r.status.count("ok"), "warn": r.status.count("warn"),
           "fail": r.status.count("fail"), "fps_per_core": r.frames_per_cpu_second()}
    _print_row("all", row)
    print(f"  goals: {_verdict(row)}")
    return row


def _png_bytes(arr: np.ndarray, writer: str) -> bytes:
    """PNG bytes as a recorder would write them: Pillow (adaptive filters: Sub, Up and ~7 % Paeth
    rows, level 1) or OpenCV's `cv2.imwrite` defaults (Sub rows only), which decode differently
    fast (docs/ingest.md, PNG decoding)."""
    if writer == "opencv":
        import cv2

        ok, buf = cv2.imencode(".png", arr if arr.ndim == 2 else arr[..., ::-1])
        assert ok
        return buf.tobytes()
    from dlo_data.ingest.images import encode_png

    return encode_png(arr)


def _write_recordings(src: Path, n: int, seed: int, cam, per_recording: int = 5,
                      writer: str = "pillow") -> None:
    """rgbd recordings of n robustness frames in all (640x480 PNG colour + 16-bit depth): each
    recording one scene, its rope pushed between frames (robustness.robustness_sequences), with
    actions.jsonl deltas as long as the largest point move, so the tracking prior sees the
    sequence a rig would record (a different rope every frame would be a jump every frame)."""
    from dlo_data.perception.robustness import robustness_sequences

    sizes = [per_recording] * (n // per_recording) + ([n % per_recording] if n % per_recording
                                                      else [])
    for r, size in enumerate(sizes):
        rec = src / f"episode_{r:03d}"
        (rec / "color").mkdir(parents=True)
        (rec / "depth").mkdir()
        cam.to_json(rec / "camera.json")
        seq = next(robustness_sequences(1, size, seed + r, bad_share=0.0, camera=cam))
        for k, rf in enumerate(seq.frames):
            (rec / "color" / f"{k:06d}.png").write_bytes(_png_bytes(rf.frame.color, writer))
            (rec / "depth" / f"{k:06d}.png").write_bytes(_png_bytes(rf.frame.depth, writer))
        rows = [{"left_active": True, "left_index": 10, "left_delta": [seq.moved_m[k + 1], 0.0],
                 "right_active": False, "right_index": 0, "right_delta": [0.0, 0.0]}
                for k in range(size - 1)]
        (rec / "actions.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def _library_decode_ms(pngs: list[Path]) -> float:
    """CPU ms a frame to read and decode colour (pyspng) + depth (OpenCV) PNGs with the
    libraries alone: an anchor of the machine's speed that no change of ingest's own decoding
    code moves (the decode-only anchor above does move with it)."""
    import cv2
    import pyspng

    t0 = time.process_time()
    for c in pngs:
        pyspng.load(c.read_bytes())
        buf = np.frombuffer((c.parent.parent / "depth" / c.name).read_bytes(), np.uint8)
        cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    return 1000 * (time.process_time() - t0) / len(pngs)


def run_ingest(n: int, seed: int, runs: int = 1, writer: str = "pillow") -> float:
    """Frames/s per core of `dlo-data ingest` (one worker) on rgbd recordings of robustness
    frames (5 a recording: 20 scenes in 100 frames), against the anchor of decoding the same
    PNGs alone (same run).

    A 3-frame ingest runs first: one-off imports (OpenCV, pyarrow's lazy pandas import on the
    first Parquet write, ~0.7 s) are process start-up, not per-frame work.
    """
    from dlo_data.ingest import ingest
    from dlo_data.ingest.images import decode_color, decode_depth
    from dlo_data.perception._deps import require
    from dlo_data.perception.camera import CameraModel

    require("cv2", "opencv-python-headless").setNumThreads(1)
    cam = CameraModel.preset("d435", height_m=0.75, tilt_deg=10.0)
    with tempfile.TemporaryDirectory() as tmp:
        warm = Path(tmp) / "warm"
        _write_recordings(warm, 3, seed + 1000, cam)
        t0 = time.process_time()
        ingest(warm, Path(tmp) / "ds_warm", fmt="rgbd", workers=1)
        cold_s = time.process_time() - t0
        src = Path(tmp) / "src"
        _write_recordings(src, n, seed, cam, writer=writer)
        pngs = sorted(src.glob("episode_*/color/*.png"))
        rates = []
        for run in range(runs):
            t0 = time.process_time()
            for k, c in enumerate(pngs):
                d = c.parent.parent / "depth" / c.name
                decode_color(c, file=str(c), frame=k)
                decode_depth(d, file=str(d), frame=k)
            decode_fps = n / (time.process_time() - t0)
            lib_ms = _library_decode_ms(pngs)
            load = os.getloadavg()
            t0 = time.process_time()
            summary = ingest(src, Path(tmp) / f"ds{run}", fmt="rgbd", workers=1)
            cpu = time.process_time() - t0
            fps = n / cpu
            rates.append(fps)
            print(f"[ingest run {run + 1}/{runs}] {n} frames in rgbd recordings of 5 (640x480 "
                  f"PNG by {writer}, robustness scenes), one worker, load average "
                  f"{load[0]:.2f}: {fps:.1f} frames/s per core ({1000 * cpu / n:.1f} ms a frame), "
                  f"{summary.transitions} transitions stored, rejected {dict(summary.rejected)}; "
                  f"anchor (decoding colour + depth PNG only) {1000 / decode_fps:.1f} ms a "
                  f"frame, ingest / decode-only = {fps / decode_fps:.2f}; library anchor "
                  f"(the same PNGs by pyspng + OpenCV, no project code) {lib_ms:.1f} ms, "
                  f"ingest / library anchor = {lib_ms * fps / 1000:.2f}")
    fps = float(min(rates))
    print(f"  through ingest: min {fps:.1f}, median {float(np.median(rates)):.1f} frames/s per "
          f"core over {runs} run(s); first 3-frame ingest of the process {cold_s:.2f} s CPU "
          "(one-off imports, not counted)")
    return fps


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", choices=("both", "renderer", "robustness", "sequences", "all",
                                      "crossings", "crossing-sequences"),
                    default="both", help="crossings: the harder crossing set (issue 37)")
    ap.add_argument("--recordings", type=int, default=40, help="robustness sequences")
    ap.add_argument("--ingest-frames", type=int, default=100, help="0 = skip the ingest run")
    ap.add_argument("--runs", type=int, default=1, help="ingest throughput runs (min is kept)")
    ap.add_argument("--png-writer", choices=("pillow", "opencv"), default="pillow",
                    help="who writes the benchmark's PNGs (their row filters differ)")
    ap.add_argument("--through-ingest", action="store_true",
                    help="only the ingest throughput run (no accuracy sets)")
    args = ap.parse_args(argv)
    if args.through_ingest:
        fps = run_ingest(args.ingest_frames or 100, args.seed, args.runs, args.png_writer)
        print(f"through ingest >= {GOALS['fps_per_core']:g} frames/s/core: "
              f"{'MET' if fps >= GOALS['fps_per_core'] else 'NOT MET'}")
        return 0 if fps >= GOALS["fps_per_core"] else 1
    cpu = platform.processor() or platform.machine()
    print(f"machine: {cpu}, {os.cpu_count()} cores, python {platform.python_version()}")
    rows = []
    if args.set in ("both", "renderer", "all"):
        rows.append(run_renderer(args.frames, args.seed))
    if args.set in ("both", "robustness", "all"):
        rows.append(run_robustness(args.frames, args.seed))
    if args.set in ("sequences", "all"):
        rows.append(run_sequences(args.recordings, args.seed))
    if args.set in ("crossings", "all"):
        rows.append(run_robustness(args.frames, args.seed, "crossings"))
    if args.set in ("crossing-sequences", "all"):
        rows.append(run_sequences(args.recordings, args.seed, "crossings"))
    fps = (run_ingest(args.ingest_frames, args.seed, args.runs, args.png_writer)
           if args.ingest_frames > 0 else None)
    met = all("NOT" not in _verdict(r) for r in rows) and (fps is None or fps >= 30.0)
    print(f"all goals {'MET' if met else 'NOT MET'}")
    return 0 if met else 1


if __name__ == "__main__":
    sys.exit(main())
