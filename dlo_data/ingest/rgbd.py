"""Reader for raw RGB-D episode folders: colour + 16-bit depth images per frame and camera.json.

One folder is one recording:
```
episode_000/
  camera.json          intrinsics, distortion, depth_scale, T_table_from_camera (required)
  color/000000.png     colour frames (PNG or JPEG); also accepted: colour/, rgb/
  depth/000000.png     16-bit depth counts of depth_scale, aligned to colour, same file stems
  actions.jsonl        T rows in the schema's form: left_active, left_index, left_delta [dx, dy]
                       (m), right_*; optional "timestamp" (s) of the frame the action leaves
  or frames.jsonl      the rig's rows, one per frame: tgtA/tgtB (table frame, m; null if idle),
                       linkA/linkB (-1 if idle), optional execA/execB, rc, t/timestamp, rest
  timestamps.txt       optional: T+1 frame times in seconds, one per line
```
With frames.jsonl, a row's rope action leads from its frame to the next; rows with `"rest":
false` (frames taken while the rope moved) are skipped; the last rest row's action is ignored.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from dlo_data.ingest import perceive_frames as pf
from dlo_data.ingest.base import IngestContext, Recording
from dlo_data.ingest.errors import IngestError
from dlo_data.ingest.frames import Frame, check_counts, episodes_from_frames
from dlo_data.ingest.images import decode_color, decode_depth
from dlo_data.ingest.limits import read_text
from dlo_data.ingest.rope_action import (
    IDLE,
    StepAction,
    is_rig_row,
    is_schema_row,
    rig_step,
    schema_step,
)
from dlo_data.records import EpisodeRecord

FORMAT = "rgbd"
DESCRIPTION = "episode folders with camera.json, color/ + depth/ images and actions.jsonl"
CAMERA = "camera.json"
COLOR_DIRS = ("color", "colour", "rgb")
DEPTH_DIR = "depth"
IMAGE_EXT = (".png", ".jpg", ".jpeg")


def _is_episode(d: Path) -> bool:
    return (d / CAMERA).is_file() and any((d / c).is_dir() for c in COLOR_DIRS)


def detect(src: Path) -> bool:
    return src.is_dir() and (_is_episode(src) or any(
        _is_episode(p.parent) for p in src.rglob(CAMERA)))


def discover(src: Path) -> list[Recording]:
    if _is_episode(src):
        return [Recording(src, FORMAT, src.name)]
    eps = sorted(p.parent for p in src.rglob(CAMERA) if _is_episode(p.parent))
    return [Recording(e, FORMAT, str(e.relative_to(src))) for e in eps]


def _images(d: Path) -> list[Path]:
    return sorted(p for p in d.iterdir() if p.suffix.lower() in IMAGE_EXT)


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    rows = []
    for n, line in enumerate(read_text(path).split("\n")):  # JSON may hold U+2028 raw
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as e:
            raise IngestError(f"line {n + 1} is not JSON: {e}", file=str(path),
                              reason="bad_actions") from None
        if not isinstance(row, dict):
            raise IngestError(f"line {n + 1} is not a JSON object", file=str(path),
                              reason="bad_actions")
        rows.append(row)
    return rows


def parse_schema_rows(rows: list[dict[str, Any]], file: str) -> list[StepAction]:
    out = []
    for k, row in enumerate(rows):
        try:
            out.append(schema_step(row))
        except KeyError as e:
            raise IngestError(
                f"action row {k}: missing keys {e} (the row has {', '.join(sorted(row))}); "
                "expected left_active, left_index, left_delta [dx, dy] in metres and the same "
                "for right (or map your own fields with --action-hook)",
                file=file, frame=k, reason="missing_keys",
            ) from None
        except (ValueError, TypeError) as e:
            raise IngestError(
                f"action row {k} is malformed ({type(e).__name__}: {e}); expected left_active, "
                "left_index, left_delta [dx, dy] in metres and the same for right",
                file=file, frame=k, reason="bad_actions",
            ) from None
    return out


def _rig_rows(rows: list[dict[str, Any]], file: str) -> tuple[list[int], list[StepAction],
                                                                list[float | None]]:
    """(kept frame positions, actions between kept frames, their times) of frames.jsonl rows."""
    if rows and not any(is_rig_row(r) for r in rows):
        keys = sorted(rows[0])
        raise IngestError(
            f"frames.jsonl rows carry no rope action (keys: {', '.join(keys)}); joint-space "
            "vectors (positions, action_requested, action_sent) are not the rope action: add "
            "tgtA/tgtB/linkA/linkB per row or give actions.jsonl in the schema's form",
            file=file, reason="no_rope_action",
        )
    keep = [k for k, r in enumerate(rows) if r.get("rest", True)]
    steps = []
    for k in keep[:-1]:
        try:
            steps.append(rig_step(rows[k]))
        except (TypeError, ValueError) as e:
            raise IngestError(f"row {k} has a malformed rope action: {e}", file=file, frame=k,
                              reason="bad_actions") from None
    times = [_time(rows[k]) for k in keep]
    return keep, steps, times


def _time(row: dict[str, Any]) -> float | None:
    for key in ("timestamp", "t", "stamp"):
        if row.get(key) is not None:
            return float(row[key])
    return None


def read(recording: Recording, ctx: IngestContext) -> Iterator[EpisodeRecord]:
    d = recording.path
    camera = pf.load_camera(d / CAMERA)
    color_dir = next(d / c for c in COLOR_DIRS if (d / c).is_dir())
    colors = _images(color_dir)
    if not colors:
        raise IngestError("no colour images (.png/.jpg)", file=str(color_dir), reason="empty")
    depth_dir = d / DEPTH_DIR
    if not depth_dir.is_dir():
        raise IngestError(
            "no depth/ folder: perception needs 16-bit depth aligned to colour for every frame",
            file=str(d), frame=0, reason="missing_depth",
        )
    depths = {p.stem: p for p in _images(depth_dir)}
    keep = list(range(len(colors)))
    times: list[float | None] = [None] * len(colors)
    if (d / "actions.jsonl").is_file():
        actions_file = d / "actions.jsonl"
        rows = _read_jsonl(actions_file)
        if ctx.action_hook is not None:
            actions = [StepAction(IDLE, IDLE, timestamp=_time(r), raw=r) for r in rows]
        elif rows and not is_schema_row(rows[0]) and is_rig_row(rows[0]):
            raise IngestError("actions.jsonl holds rig rows (tgtA/linkA): name it frames.jsonl",
                              file=str(actions_file), reason="bad_actions")
        else:
            actions = parse_schema_rows(rows, str(actions_file))
        check_counts(len(colors), len(actions), file=str(color_dir),
                     actions_file=str(actions_file))
        times = [a.timestamp for a in actions] + [None]
    elif (d / "frames.jsonl").is_file():
        actions_file = d / "frames.jsonl"
        rows = _read_jsonl(actions_file)
        if len(rows) != len(colors):
            raise IngestError(
                f"{len(rows)} rows but {len(colors)} colour images in {color_dir}: frames.jsonl "
                "needs one row per frame", file=str(actions_file), reason="count_mismatch")
        if ctx.action_hook is not None:
            keep = [k for k, r in enumerate(rows) if r.get("rest", True)]
            actions = [StepAction(IDLE, IDLE, raw=rows[k]) for k in keep[:-1]]
            times = [_time(rows[k]) for k in keep]
        else:
            keep, actions, times = _rig_rows(rows, str(actions_file))
    else:
        raise IngestError("no actions.jsonl or frames.jsonl: the per-step rope actions are needed",
                          file=str(d), reason="no_rope_action")
    ts_file = d / "timestamps.txt"
    if ts_file.is_file():
        vals = [float(x) for x in read_text(ts_file).split()]
        if len(vals) != len(colors):
            raise IngestError(f"{len(vals)} time stamps for {len(colors)} frames",
                              file=str(ts_file), reason="count_mismatch")
        times = [vals[k] for k in keep]
    elif times and times[-1] is None and any(t is not None for t in times[:-1]):
        times = [None] * len(times)  # actions.jsonl times cover T of T+1 frames: not enough

    def frames() -> Iterator[Frame]:
        for pos, k in enumerate(keep):
            cpath = colors[k]
            fr = Frame(index=pos, file=str(cpath), timestamp=times[pos])
            dpath = depths.get(cpath.stem)
            try:
                fr.color = decode_color(cpath, file=str(cpath), frame=pos)
                if dpath is None:
                    raise IngestError(f"no depth image {cpath.stem}.png in {depth_dir}",
                                      file=str(cpath), frame=pos, reason="missing_depth")
                fr.file = str(dpath)
                fr.depth = decode_depth(dpath, file=str(dpath), frame=pos)
                fr.file = str(cpath)
            except IngestError as e:
                if e.kind not in ("corrupt_image", "missing_depth", "missing_image", "not_a_file"):
                    raise
                fr.problem = (e.kind, e.reason)
            yield fr

    yield from episodes_from_frames(
        frames(), actions, camera=camera, recording=recording, ctx=ctx,
        actions_file=str(actions_file), meta={"camera": pf.camera_to_dict(camera)},
    )
