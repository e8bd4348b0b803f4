"""Reader for ALOHA / ACT HDF5 episodes (`episode_{idx}.hdf5`), raw or JPEG-compressed images.

ALOHA stores joint-space data: `/action` (T, 14) is joint targets, not the rope action, and no
depth by default, so two additions are needed and read here (see docs/ingest.md):
```
/observations/images/<cam>    (T, H, W, 3) uint8, or (T, padded) uint8 JPEG bytes (root attr
                              `compress`, lengths in /compress_len); the standard layout
/observations/depth/<cam>     (T, H, W[, 1]) uint16 depth counts aligned to colour
                              (also accepted: /observations/images_depth/<cam>,
                              /observations/images/<cam>_depth); or padded PNG bytes (T, padded)
/rope_action/                 group: frame (K+1,) int rest-frame indices into 0..T-1 (default
                              all frames), active (K, 2) bool (left, right), index (K, 2) int,
                              and delta (K, 2, 2) m or target (K, 2, 3) m (NaN when idle);
                              attrs: camera (which <cam>), camera_json (the camera model)
/rope_state                   optional (K+1, 70, 3) m: states already known, no perception
```
A sidecar `episode_{idx}.rope_action.json` ({"camera", "frame", "actions": [schema rows]}) may
replace the group, and `camera.json` (or `camera_<cam>.json`) beside the file the attribute.
Times are frame / fps (root attr `fps`, default ALOHA's 50 Hz). Frames are read one at a time.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from dlo_data.errors import MissingDependencyError
from dlo_data.ingest import perceive_frames as pf
from dlo_data.ingest.base import IngestContext, Recording
from dlo_data.ingest.errors import IngestError
from dlo_data.ingest.frames import Frame, check_counts, episodes_from_frames
from dlo_data.ingest.images import decode_color, decode_depth
from dlo_data.ingest.limits import check_dataset, check_regular, read_text
from dlo_data.ingest.rgbd import parse_schema_rows
from dlo_data.ingest.rope_action import HandCommand, StepAction, rig_hand
from dlo_data.records import EpisodeRecord

FORMAT = "aloha-hdf5"
DESCRIPTION = "ALOHA/ACT episode_*.hdf5 files with depth and a /rope_action group"
SUFFIXES = (".hdf5", ".h5")
DEPTH_PATHS = ("observations/depth/{cam}", "observations/images_depth/{cam}",
               "observations/images/{cam}_depth")
ALOHA_FPS = 50.0


def _h5py() -> Any:
    try:
        import h5py
    except ImportError:
        raise MissingDependencyError(
            "reading ALOHA HDF5 needs h5py: pip install 'dlo-data[ingest]' (or h5py)"
        ) from None
    return h5py


def detect(src: Path) -> bool:
    if src.is_file():
        return src.suffix in SUFFIXES
    return src.is_dir() and any(next(src.rglob(f"*{s}"), None) for s in SUFFIXES)


def discover(src: Path) -> list[Recording]:
    if src.is_file():
        return [Recording(src, FORMAT, src.name)]
    files = sorted(p for s in SUFFIXES for p in src.rglob(f"*{s}"))
    return [Recording(p, FORMAT, str(p.relative_to(src))) for p in files]


def _attr_str(v: Any) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)


def _depth_dataset(f: Any, cam: str) -> Any | None:
    for pattern in DEPTH_PATHS:
        p = pattern.format(cam=cam)
        if p in f:
            return f[p]
    return None


def _choose_camera(f: Any, path: Path, wanted: str | None) -> str:
    if "observations/images" not in f:
        raise IngestError("no /observations/images group: not an ALOHA episode", file=str(path),
                          reason="unknown_layout")
    cams = [c for c in f["observations/images"] if not c.endswith("_depth")]
    if wanted:
        if wanted not in cams:
            raise IngestError(f"camera {wanted!r} not in /observations/images ({cams})",
                              file=str(path), reason="bad_camera")
        return wanted
    with_depth = [c for c in cams if _depth_dataset(f, c) is not None]
    if len(with_depth) == 1:
        return with_depth[0]
    pool = with_depth or cams
    if "cam_high" in pool:
        return "cam_high"
    if len(pool) == 1:
        return pool[0]
    raise IngestError(f"several cameras {pool}: name one in /rope_action attr 'camera'",
                      file=str(path), reason="bad_camera")


def _actions(f: Any, path: Path, n_frames: int) -> tuple[np.ndarray, list[StepAction], str,
                                                         str | None]:
    """(rest frame indices, actions, where they came from, camera named there)."""
    sidecar = path.with_name(path.stem + ".rope_action.json")
    if "rope_action" in f:
        g = f["rope_action"]
        where = f"{path}:/rope_action"
        missing = [k for k in ("active", "index") if k not in g]
        if "delta" not in g and "target" not in g:
            missing.append("delta (or target)")
        if missing:
            raise IngestError(f"missing keys {', '.join(missing)} in /rope_action (it has "
                              f"{', '.join(sorted(g)) or 'nothing'})", file=str(path),
                              reason="missing_keys")
        for k in ("frame", "active", "index", "delta", "target"):
            if k in g:
                check_dataset(g[k], f"/rope_action/{k}", file=str(path))
        frames = np.asarray(g["frame"][()]) if "frame" in g else np.arange(n_frames)
        cam = _attr_str(g.attrs["camera"]) if "camera" in g.attrs else None
        active = flag_array(g["active"][()], "/rope_action/active", path)
        index = index_array(g["index"][()], active, "/rope_action/index", path)
        for k in ("delta", "target", "frame"):
            if k in g:
                check_real(g[k], f"/rope_action/{k}", path)
        steps = []
        for k in range(len(active)):
            hands = []
            problem: tuple[str, str] | None = None
            for h in range(2):
                if "target" in g:
                    t = np.asarray(g["target"][k, h], dtype=np.float64)
                    link = int(index[k, h]) if active[k, h] else -1
                    cmd, flag = rig_hand(t if active[k, h] else None, link)
                    problem = problem or flag  # flagged steps are dropped and split, as tuples
                else:
                    d = np.asarray(g["delta"][k, h], dtype=np.float64)
                    cmd = HandCommand(True, int(index[k, h]), (float(d[0]), float(d[1]))) \
                        if active[k, h] else HandCommand(False)
                hands.append(cmd)
            steps.append(StepAction(hands[0], hands[1], problem=problem))
        return frames.astype(np.int64), steps, where, cam
    if sidecar.is_file():
        try:
            d = json.loads(read_text(sidecar))
            rows = d["actions"]
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            raise IngestError(f"malformed rope action sidecar ({e}); expected "
                              '{"frame": [...], "actions": [schema rows]}', file=str(sidecar),
                              reason="bad_actions") from None
        frames = np.asarray(d.get("frame", range(n_frames)), dtype=np.int64)
        return frames, parse_schema_rows(rows, str(sidecar)), str(sidecar), d.get("camera")
    raise IngestError(
        "no rope action: /action is the joint-space command (14 joint targets), not the rope "
        f"action; add a /rope_action group (frame, active, index, delta) or {sidecar.name}",
        file=str(path), reason="no_rope_action",
    )


def check_real(ds: Any, what: str, path: Path) -> None:
    """A dataset of real numbers: complex, string or compound data is refused, not cast."""
    kind = np.dtype(ds.dtype).kind
    if kind not in "biuf":
        raise IngestError(f"{what} has dtype {ds.dtype}: real numbers are needed",
                          file=str(path), reason="bad_dtype")


def flag_array(raw: Any, what: str, path: Path) -> np.ndarray:
    """Boolean flags stored as bool or 0/1 numbers; 0.5 or 2 is an error, not "true"."""
    a = np.asarray(raw)
    if a.dtype.kind == "b":
        return a
    if a.dtype.kind in "iuf":
        bad = np.argwhere(~np.isin(a, (0, 1)))
        if bad.size:
            at = tuple(int(i) for i in bad[0])
            raise IngestError(f"{what}{list(at)} is {a[at].item()!r}: flags must be true/false "
                              "(0/1)", file=str(path), frame=at[0], reason="bad_actions")
        return a.astype(bool)
    raise IngestError(f"{what} has dtype {a.dtype}: flags must be bool or 0/1",
                      file=str(path), reason="bad_dtype")


def index_array(raw: Any, active: np.ndarray, what: str, path: Path) -> np.ndarray:
    """Whole grasp indices; a fractional one of an active hand (3.7) is an error, not 3."""
    a = np.asarray(raw)
    if a.dtype.kind in "iu":
        return a.astype(np.int64)
    if a.dtype.kind != "f":
        raise IngestError(f"{what} has dtype {a.dtype}: whole numbers are needed",
                          file=str(path), reason="bad_dtype")
    if a.shape == active.shape:
        bad = np.argwhere(active & ~((a == np.round(a)) & np.isfinite(a)))
        if bad.size:
            at = tuple(int(i) for i in bad[0])
            raise IngestError(f"{what}{list(at)} is {a[at].item()!r}: grasp indices must be whole "
                              "numbers", file=str(path), frame=at[0], reason="bad_actions")
    return np.where(np.isfinite(a), a, -1).astype(np.int64)


def _camera(f: Any, path: Path, cam: str, ctx: IngestContext) -> Any:
    g = f.get("rope_action")
    if g is not None and "camera_json" in g.attrs:
        return pf.camera_from_dict(json.loads(_attr_str(g.attrs["camera_json"])),
                                   file=f"{path}:/rope_action.attrs[camera_json]")
    for side in (path.parent / f"camera_{cam}.json", path.parent / "camera.json"):
        if side.is_file():
            return pf.load_camera(side)
    raise IngestError(
        f"no camera model: add /rope_action attr camera_json or camera_{cam}.json / camera.json "
        "beside the file (intrinsics, depth_scale, T_table_from_camera)",
        file=str(path), reason="no_camera",
    )


def read(recording: Recording, ctx: IngestContext) -> Iterator[EpisodeRecord]:
    h5py = _h5py()
    path = recording.path
    check_regular(path)  # a FIFO or device named *.hdf5 is refused before h5py opens it
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise IngestError(f"cannot open HDF5 file: {e}", file=str(path),
                          reason="unreadable") from None
    with f:
        states = f["rope_state"] if "rope_state" in f else None
        if states is not None:
            check_dataset(states, "/rope_state", file=str(path))  # read whole, so bounded whole
            check_real(states, "/rope_state", path)
        if "observations/images" in f:
            first = next(iter(f["observations/images"].values()))
            n_total = int(first.shape[0])
        elif states is not None:
            n_total = int(states.shape[0])
        else:
            raise IngestError("no /observations/images and no /rope_state", file=str(path),
                              reason="unknown_layout")
        rest, actions, where, cam_named = _actions(f, path, n_total)
        check_counts(len(rest), len(actions), file=str(path), actions_file=where)
        if rest.size and (rest.min() < 0 or rest.max() >= n_total):
            raise IngestError(f"rest frame indices must be in 0..{n_total - 1}, got "
                              f"{rest.min()}..{rest.max()}", file=where, reason="bad_actions")
        fps = float(f.attrs.get("fps", ALOHA_FPS))
        if states is not None:
            if states.shape[0] == len(rest):
                pick = np.arange(len(rest))
            elif states.shape[0] == n_total:
                pick = rest
            else:
                raise IngestError(f"/rope_state has {states.shape[0]} rows for {len(rest)} rest "
                                  f"frames", file=str(path), reason="count_mismatch")
            frames = (Frame(index=k, file=f"{path}:/rope_state", state=states[int(pick[k])],
                            timestamp=float(rest[k]) / fps) for k in range(len(rest)))
            yield from episodes_from_frames(frames, actions, camera=None, recording=recording,
                                            ctx=ctx, actions_file=where)
            return
        cam = _choose_camera(f, path, cam_named)
        color_ds = f[f"observations/images/{cam}"]
        depth_ds = _depth_dataset(f, cam)
        if depth_ds is None:
            looked = ", ".join("/" + p.format(cam=cam) for p in DEPTH_PATHS)
            raise IngestError(
                f"camera {cam!r} has no depth (looked for {looked}) and the file has no "
                "/rope_state: depth aligned to colour, or the states, are needed",
                file=str(path), frame=0, reason="missing_depth",
            )
        for ds in (color_ds, depth_ds):
            check_dataset(ds, ds.name, file=str(path), per_row=True)
        camera = _camera(f, path, cam, ctx)
        cname, dname = f"{path}:{color_ds.name}", f"{path}:{depth_ds.name}"

        def frames() -> Iterator[Frame]:
            for k, t in enumerate(rest):
                t = int(t)
                fr = Frame(index=k, file=f"{cname}[{t}]", timestamp=t / fps)
                try:
                    fr.color = _image(color_ds, t, cname, k, decode_color)
                    fr.depth = _image(depth_ds, t, dname, k, decode_depth)
                except IngestError as e:
                    if e.kind != "corrupt_image":
                        raise
                    fr.problem = (e.kind, e.reason)
                yield fr

        yield from episodes_from_frames(
            frames(), actions, camera=camera, recording=recording, ctx=ctx, actions_file=where,
            meta={"camera_name": cam, "camera": pf.camera_to_dict(camera)},
        )


def _image(ds: Any, t: int, name: str, k: int, decode: Any) -> np.ndarray:
    """Frame t of a raw (T, H, W[, C]) dataset or of padded encoded bytes (T, padded) uint8."""
    row = ds[t]
    if ds.ndim == 2 and ds.dtype == np.uint8:
        # JPEG stops at its EOI marker and PNG at IEND: the zero padding after it is ignored
        return decode(row.tobytes(), file=f"{name}[{t}]", frame=k)
    return np.asarray(row)
