"""Reader for LeRobot v3 datasets with colour and depth image features.

Read: `meta/info.json` (features, fps, data_path) and `data/chunk-*/file-*.parquet`, one
recording per `episode_index`, streamed in small batches from the row groups that hold it.
Images: features of dtype `image` (PNG/JPEG bytes in the Parquet column, HF `Image` struct or
plain binary); depth is an image feature of shape (H, W, 1) holding 16-bit PNG. A colour feature
of dtype `video` is decoded with PyAV when it is installed (`videos/<key>/chunk-*/file-*.mp4`,
placed by `meta/episodes`' from_timestamp); depth stored as video is refused (lossy, not depth).
The rope action is not LeRobot's joint-space `action`; the dataset must add
```
rope_action   float32 [8]: left_active, left_index, left_dx, left_dy, right_active, right_index,
              right_dx, right_dy (metres), on the row of the frame the action leaves
rope_rest     bool [1], optional: which rows are rest states (default: every row)
meta/camera.json   the camera model (intrinsics, depth_scale, T_table_from_camera); optional
              keys color_key / depth_key pick the features when there are several
```
`observation.rope_state` float32 [210] (or [70, 3]) may replace images: states without perception.
A dataset written by `dlo-data export --format lerobot` is read too: there `action` [8] and
`observation.state` [210] carry the rope action and state, recognised by their feature names
(`left_active` ... `right_dy`, `s00_x` ... `s69_z`), never by shape alone; its `dlo.timestamp`
holds the recorded times.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from dlo_data.ingest import perceive_frames as pf
from dlo_data.ingest.base import IngestContext, Recording
from dlo_data.ingest.errors import IngestError
from dlo_data.ingest.frames import Frame, check_counts, episodes_from_frames
from dlo_data.ingest.images import decode_color, decode_depth
from dlo_data.ingest.limits import check_regular, read_text
from dlo_data.ingest.rope_action import (
    IDLE,
    HandCommand,
    StepAction,
    real_vector,
    strict_bool,
    strict_int,
)
from dlo_data.lerobot_format import ACTION_NAMES, INFO_PATH, IS_REAL, STATE_NAMES
from dlo_data.records import EpisodeRecord

FORMAT = "lerobot"
DESCRIPTION = "a LeRobot v3 folder (meta/info.json, data/*.parquet) with rope_action"
CAMERA_PATH = "meta/camera.json"
DATA_GLOB = "data/chunk-*/file-*.parquet"
ROPE_ACTION = "rope_action"
ROPE_REST = "rope_rest"
ROPE_STATE = "observation.rope_state"
ROPE_ACTION_NAMES = ACTION_NAMES  # the names our LeRobot export writes, recognised on the way in
ROPE_STATE_NAMES = STATE_NAMES
BATCH_ROWS = 16
EPISODES_GLOB = "meta/episodes/chunk-*/file-*.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"


def detect(src: Path) -> bool:
    return (src / INFO_PATH).is_file()


def _info(src: Path) -> dict[str, Any]:
    try:
        info = json.loads(read_text(src / INFO_PATH))
    except (OSError, json.JSONDecodeError) as e:
        raise IngestError(f"cannot read LeRobot info: {e}", file=str(src / INFO_PATH),
                          reason="unknown_layout") from None
    if not isinstance(info, dict) or "features" not in info:
        raise IngestError("info.json has no features", file=str(src / INFO_PATH),
                          reason="unknown_layout")
    version = str(info.get("codebase_version", ""))
    if version and not version.startswith("v3"):
        raise IngestError(f"LeRobot {version} dataset; only v3 layouts are read",
                          file=str(src / INFO_PATH), reason="unknown_layout")
    return info


def _data_files(src: Path) -> list[Path]:
    files = sorted(src.glob(DATA_GLOB))
    for f in files:  # a FIFO or device named like a shard is refused, not opened
        check_regular(f)
    return files


def discover(src: Path) -> list[Recording]:
    import pyarrow.parquet as pq

    _info(src)
    episodes: set[int] = set()
    for f in _data_files(src):
        col = pq.read_table(f, columns=["episode_index"]).column(0)
        episodes.update(int(e) for e in np.unique(col.to_numpy()))
    return [Recording(src, FORMAT, f"episode_{e:06d}", part=e) for e in sorted(episodes)]


def _features(info: dict[str, Any], camera_doc: dict[str, Any], file: str
              ) -> tuple[str | None, str | None]:
    feats = info["features"]
    images = {k: v for k, v in feats.items() if v.get("dtype") in ("image", "video")}

    def channels(v: dict[str, Any]) -> int:
        shape = v.get("shape") or []
        return int(shape[-1]) if len(shape) == 3 else 3

    depth_keys = [k for k, v in images.items() if channels(v) == 1 or "depth" in k]
    color_keys = [k for k in images if k not in depth_keys]
    depth = camera_doc.get("depth_key") or (depth_keys[0] if len(depth_keys) == 1 else None)
    color = camera_doc.get("color_key")
    if color is None and depth is not None:
        stem = depth.replace("_depth", "").replace(".depth", ".images")
        color = stem if stem in color_keys else None
    if color is None and len(color_keys) == 1:
        color = color_keys[0]
    if depth_keys and depth is None or color_keys and color is None:
        raise IngestError(
            f"several image features (colour {color_keys}, depth {depth_keys}): name them in "
            "meta/camera.json as color_key and depth_key", file=file, reason="bad_camera")
    if depth is not None and images[depth].get("dtype") == "video":
        raise IngestError(
            f"depth feature {depth!r} is stored as video: lossy video cannot carry depth; "
            "re-export it as an image feature of 16-bit PNG", file=file,
            reason="unsupported_video")
    return color, depth


def _video_place(src: Path, info: dict[str, Any], key: str, ep_index: int) -> tuple[Path, float]:
    """(mp4 file, from_timestamp) of one episode's video of feature `key`."""
    import pyarrow.parquet as pq

    pre = f"videos/{key}/"
    for f in sorted(src.glob(EPISODES_GLOB)):
        t = pq.read_table(f).to_pylist()
        for row in t:
            if int(row.get("episode_index", -1)) != ep_index:
                continue
            try:
                chunk, file_i = int(row[pre + "chunk_index"]), int(row[pre + "file_index"])
                start = float(row.get(pre + "from_timestamp") or 0.0)
            except (KeyError, TypeError, ValueError):
                break
            pattern = info.get("video_path", VIDEO_PATH)
            return src / pattern.format(video_key=key, chunk_index=chunk, file_index=file_i), start
    raise IngestError(
        f"meta/episodes has no {pre}chunk_index/file_index/from_timestamp for episode "
        f"{ep_index}: cannot place its video", file=str(src / "meta" / "episodes"),
        reason="unknown_layout")


def _image_bytes(cell: Any) -> bytes | None:
    if cell is None:
        return None
    if isinstance(cell, dict):
        return cell.get("bytes")
    return bytes(cell)


def _hand(v: np.ndarray, side: str) -> HandCommand:
    """One hand of rope_action [active, index, dx, dy]: active 0/1 and a whole index, never
    rounded (a 3.7 index is an error, not segment 4)."""
    if not strict_bool(v[0], f"{side}_active"):
        return IDLE
    return HandCommand(True, strict_int(v[1], f"{side}_index"), (float(v[2]), float(v[3])))


def _actions(rows: list[dict[str, Any]], key: str, where: str) -> list[StepAction]:
    out = []
    for k, r in enumerate(rows[:-1]):
        try:
            v = real_vector(r[key], key)
            out.append(StepAction(_hand(v[:4], "left"), _hand(v[4:], "right")))
        except (TypeError, ValueError) as e:
            raise IngestError(f"row {k}: {e}", file=where, frame=k,
                              reason="bad_actions") from None
    return out


def read(recording: Recording, ctx: IngestContext) -> Iterator[EpisodeRecord]:
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    src, ep_index = recording.path, int(recording.part or 0)
    info = _info(src)
    feats = info["features"]
    info_file = str(src / INFO_PATH)
    action_key = _named(feats, ROPE_ACTION, "action", ROPE_ACTION_NAMES)
    state_key = _named(feats, ROPE_STATE, "observation.state", ROPE_STATE_NAMES)
    time_key = "dlo.timestamp" if "dlo.timestamp" in feats else "timestamp"
    if action_key is None:
        raise IngestError(
            "no rope_action feature: LeRobot's `action` is the joint-space command, not the rope "
            "action; add rope_action float32 [8] (left_active, left_index, left_dx, left_dy, "
            "right_...)", file=info_file, reason="no_rope_action")
    has_state = state_key is not None
    camera_doc: dict[str, Any] = {}
    if (src / CAMERA_PATH).is_file():
        camera_doc = json.loads(read_text(src / CAMERA_PATH))
    color_key, depth_key = (None, None) if has_state else _features(info, camera_doc, info_file)
    if not has_state and depth_key is None:
        raise IngestError(
            "no depth image feature (shape (H, W, 1)) and no observation.rope_state: depth "
            "aligned to colour, or the states, are needed", file=info_file, frame=0,
            reason="missing_depth")
    if not has_state and color_key is None:
        raise IngestError("no colour image feature", file=info_file, reason="missing_color")
    camera = None if has_state else (
        pf.load_camera(src / CAMERA_PATH) if (src / CAMERA_PATH).is_file() else None)
    if not has_state and camera is None:
        raise IngestError("no meta/camera.json (intrinsics, depth_scale, T_table_from_camera)",
                          file=str(src), reason="no_camera")
    # pass 1: the small columns of this episode's rows; images are read in pass 2, a few at once
    rows: list[dict[str, Any]] = []  # per rest frame: action, time, and where its images are
    for f in _data_files(src):
        pqf = pq.ParquetFile(f)
        names = pqf.schema_arrow.names
        groups = _row_groups(pqf, ep_index)
        if not groups:
            continue
        meta_cols = [c for c in dict.fromkeys(("episode_index", "frame_index", action_key,
                                               time_key, "timestamp", ROPE_REST, IS_REAL))
                     if c in names]
        offset = 0  # row position within the selected row groups
        for batch in pqf.iter_batches(batch_size=1024, row_groups=groups, columns=meta_cols):
            sel = pc.equal(batch.column("episode_index"), ep_index).to_numpy(
                zero_copy_only=False)
            for r in np.flatnonzero(sel):
                rec = {c: batch.column(c)[int(r)].as_py() for c in meta_cols}
                if rec.get(ROPE_REST, True) in (False, [False]):
                    continue
                rec["_file"], rec["_pos"] = f, offset + int(r)
                rows.append(rec)
            offset += batch.num_rows
    if not rows:
        raise IngestError(f"episode {ep_index} has no rows", file=str(src), reason="empty")
    where = f"{src}:{action_key}"
    actions = _actions(rows, action_key, where)
    check_counts(len(rows), len(actions), file=str(src), actions_file=where)

    video = None
    if not has_state and feats[color_key].get("dtype") == "video":
        from dlo_data.ingest.video import VideoFrames

        vpath, v_start = _video_place(src, info, color_key, ep_index)
        video = VideoFrames(vpath, float(info.get("fps", 30.0)))

    def frames() -> Iterator[Frame]:
        wanted = [state_key] if has_state else (
            [depth_key] if video is not None else [color_key, depth_key])
        by_file: dict[Path, list[tuple[int, dict[str, Any]]]] = {}
        for k, r in enumerate(rows):
            by_file.setdefault(r["_file"], []).append((k, r))
        for f, items in by_file.items():
            pqf = pq.ParquetFile(f)
            groups = _row_groups(pqf, ep_index)
            need = {r["_pos"]: k for k, r in items}
            offset = 0
            for batch in pqf.iter_batches(batch_size=BATCH_ROWS, row_groups=groups,
                                          columns=wanted):
                hits = [(p - offset, need[p]) for p in range(offset, offset + batch.num_rows)
                        if p in need]
                offset += batch.num_rows
                for row, k in hits:
                    r = rows[k]
                    name = f"{f}:episode {ep_index}, frame_index {r['frame_index']}"
                    t = r.get(time_key)
                    fr = Frame(index=k, file=name, timestamp=None if t is None else float(t))
                    if has_state:
                        fr.state = np.asarray(batch.column(state_key)[row].as_py(),
                                              dtype=np.float64).reshape(-1, 3)
                        yield fr
                        continue
                    try:
                        if video is not None:
                            fr.color = video.at(v_start + float(r.get("timestamp") or 0.0),
                                                frame=k)
                        else:
                            cb = _image_bytes(batch.column(color_key)[row].as_py())
                            if cb is None:
                                raise IngestError("colour image is empty", file=name, frame=k,
                                                  reason="corrupt_image")
                            fr.color = decode_color(cb, file=name, frame=k)
                        db = _image_bytes(batch.column(depth_key)[row].as_py())
                        if db is not None:
                            fr.depth = decode_depth(db, file=name, frame=k)
                        else:
                            fr.problem = ("missing_depth", f"no depth image in {depth_key}")
                    except IngestError as e:
                        if e.kind != "corrupt_image":
                            raise
                        fr.problem = (e.kind, e.reason)
                    yield fr

    try:
        yield from episodes_from_frames(
            frames(), actions, camera=camera, recording=recording, ctx=ctx, actions_file=where,
            meta={"episode_index": ep_index, "color_key": color_key, "depth_key": depth_key,
                  **_recorded_source(rows)},
        )
    finally:
        if video is not None:
            video.close()


def _recorded_source(rows: list[dict[str, Any]]) -> dict[str, str]:
    """sim or real as a dlo-data export recorded it (`dlo.is_real`), so data exported and
    ingested again keeps its source; nothing for LeRobot data that does not say."""
    flags = {r[IS_REAL] for r in rows if r.get(IS_REAL) is not None}
    flags = {bool(f[0]) if isinstance(f, list) else bool(f) for f in flags}
    return {"recorded_source": "real" if flags.pop() else "sim"} if len(flags) == 1 else {}


def _named(feats: dict[str, Any], own: str, other: str, names: list[str]) -> str | None:
    """Our own feature if present, else `other` when its names say it holds the same thing."""
    if own in feats:
        return own
    f = feats.get(other) or {}
    return other if list(f.get("names") or []) == names else None


def _row_groups(pqf: Any, ep_index: int) -> list[int]:
    """Row groups whose episode_index statistics admit `ep_index` (all when unknown)."""
    md = pqf.metadata
    col = pqf.schema_arrow.get_field_index("episode_index")
    out = []
    for g in range(md.num_row_groups):
        st = md.row_group(g).column(col).statistics
        if st is None or not st.has_min_max or st.min <= ep_index <= st.max:
            out.append(g)
    return out
