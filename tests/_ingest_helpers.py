"""Builders shared by the ingest tests: rope states and the rig's tuple files."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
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
    **extra: object,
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
        execA=np.bool_(exec_a), execB=np.bool_(exec_b), rope=rope, **extra,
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


# --- rendered RGB-D episodes (through the ingest adapter, so tests follow the perception API) ---
@dataclass
class RenderedEpisode:
    camera: object
    states: list[np.ndarray]
    colors: list[np.ndarray]
    depths: list[np.ndarray]
    actions: list[dict]  # schema form, one per transition


@lru_cache(maxsize=4)
def random_state(rng: np.random.Generator) -> np.ndarray:
    """A random flat rope state (70, 3) inside a 640x480 D435 view: known ground truth."""
    from dlo_data.perception.synthetic import random_rope

    return np.asarray(random_rope(rng, loop=False, lift=False).state, dtype=np.float64)


def rendered_episode(n_frames: int = 4, seed: int = 11) -> RenderedEpisode:
    """n_frames rest frames of one rope pushed about, rendered with depth noise (cached)."""
    from dlo_data.ingest import perceive_frames as pf

    rng = np.random.default_rng(seed)
    camera = pf.preset_camera("d435")
    s = random_state(rng)
    if s[0, 0] > s[-1, 0]:
        s = s[::-1].copy()  # perception's canonical end order: smaller table x first
    states, colors, depths, actions = [], [], [], []
    for k in range(n_frames):
        c, d = pf.render_frame(s, camera, seed=seed * 100 + k)
        states.append(s)
        colors.append(c)
        depths.append(d)
        if k < n_frames - 1:
            actions.append({
                "left_active": True, "left_index": 10 + k, "left_delta": [0.01, -0.005],
                "right_active": k % 2 == 1, "right_index": 55 if k % 2 else 0,
                "right_delta": [0.0, 0.012] if k % 2 else [0.0, 0.0],
            })
            s = nudge(s, rng, step=0.015)
    return RenderedEpisode(camera, states, colors, depths, actions)


def ordering_invariant_error(pred: np.ndarray, truth: np.ndarray) -> float:
    """Median per-point distance (m), taking the better of the two end orders."""
    a = np.linalg.norm(pred - truth, axis=1)
    b = np.linalg.norm(pred[::-1] - truth, axis=1)
    return float(min(np.median(a), np.median(b)))


def write_rgbd_episode(folder: Path, ep: RenderedEpisode, *, jpeg: bool = False,
                       actions: str = "schema") -> Path:
    """An rgbd recording folder: camera.json, color/, depth/ and actions.jsonl or frames.jsonl."""
    import json

    from dlo_data.ingest.images import encode_jpeg, encode_png

    (folder / "color").mkdir(parents=True)
    (folder / "depth").mkdir()
    ep.camera.to_json(folder / "camera.json")
    for k, (c, d) in enumerate(zip(ep.colors, ep.depths)):
        ext = "jpg" if jpeg else "png"
        (folder / "color" / f"{k:06d}.{ext}").write_bytes(encode_jpeg(c) if jpeg
                                                           else encode_png(c))
        (folder / "depth" / f"{k:06d}.png").write_bytes(encode_png(d))
    if actions == "schema":
        rows = [{**a, "timestamp": 0.5 * k} for k, a in enumerate(ep.actions)]
        (folder / "actions.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        (folder / "timestamps.txt").write_text(
            "\n".join(str(0.5 * k) for k in range(len(ep.colors))) + "\n")
    else:
        lines = []
        for k in range(len(ep.colors)):
            row: dict = {"t": 1.0 + 2.0 * k, "positions": [0.0] * 14,
                         "action_requested": [0.0] * 14, "action_sent": [0.0] * 14}
            if k < len(ep.actions):
                a, s = ep.actions[k], ep.states[k]
                for hand, rig in (("left", "A"), ("right", "B")):
                    if a[f"{hand}_active"]:
                        i = a[f"{hand}_index"]
                        tgt = [s[i, 0] + a[f"{hand}_delta"][0], s[i, 1] + a[f"{hand}_delta"][1],
                               0.05]
                        row[f"tgt{rig}"], row[f"link{rig}"] = [float(x) for x in tgt], int(i)
                    else:
                        row[f"tgt{rig}"], row[f"link{rig}"] = None, -1
            lines.append(json.dumps(row) + "\n")
        (folder / "frames.jsonl").write_text("".join(lines))
    return folder


def write_aloha_episode(path: Path, ep: RenderedEpisode, *, compress: bool = False,
                        depth: bool = True, rope_action: bool = True) -> Path:
    """An ALOHA/ACT episode: rest frames at 0, 2, 4, ... with motion frames between them."""
    import h5py

    from dlo_data.ingest.images import encode_jpeg

    n = len(ep.colors)
    t_total = 2 * n - 1
    order = [k // 2 if k % 2 == 0 else k // 2 for k in range(t_total)]  # motion frame = previous
    colors = [ep.colors[i] for i in order]
    depths = [ep.depths[i] for i in order]
    with h5py.File(path, "w") as f:
        f.attrs["sim"] = False
        f.attrs["compress"] = compress
        obs = f.create_group("observations")
        for key in ("qpos", "qvel", "effort"):
            obs.create_dataset(key, data=np.zeros((t_total, 14), np.float32))
        f.create_dataset("action", data=np.zeros((t_total, 14), np.float32))
        img = obs.create_group("images")
        if compress:
            jpgs = [np.frombuffer(encode_jpeg(c, quality=95), np.uint8) for c in colors]
            pad = max(len(j) for j in jpgs) + 16
            arr = np.zeros((t_total, pad), np.uint8)
            for k, j in enumerate(jpgs):
                arr[k, : len(j)] = j
            img.create_dataset("cam_high", data=arr)
            img.create_dataset("cam_low", data=arr)
            lens = np.array([[len(j) for j in jpgs]] * 2)
            f.create_dataset("compress_len", data=lens)
        else:
            img.create_dataset("cam_high", data=np.stack(colors), chunks=(1, 480, 640, 3))
            img.create_dataset("cam_low", data=np.zeros((t_total, 4, 4, 3), np.uint8))
        if depth:
            obs.create_dataset("depth/cam_high", data=np.stack(depths), chunks=(1, 480, 640))
        if rope_action:
            g = f.create_group("rope_action")
            g.create_dataset("frame", data=np.arange(0, t_total, 2))
            g.create_dataset("active", data=np.array(
                [[a["left_active"], a["right_active"]] for a in ep.actions]))
            g.create_dataset("index", data=np.array(
                [[a["left_index"], a["right_index"]] for a in ep.actions]))
            g.create_dataset("delta", data=np.array(
                [[a["left_delta"], a["right_delta"]] for a in ep.actions], dtype=np.float64))
            g.attrs["camera"] = "cam_high"
            import json

            g.attrs["camera_json"] = json.dumps(ep.camera.to_dict())
    return path


def write_lerobot_dataset(root: Path, ep: RenderedEpisode, *, n_episodes: int = 2,
                          depth: bool = True, video: bool = False) -> Path:
    """A LeRobot v3 folder: n_episodes copies of the rendered episode in one data file."""
    import json

    import pyarrow as pa
    import pyarrow.parquet as pq

    from dlo_data.ingest.images import encode_png

    n = len(ep.colors)
    color_png = [encode_png(c) for c in ep.colors]
    depth_png = [encode_png(d) for d in ep.depths]
    img_type = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    cols: dict[str, list] = {k: [] for k in (
        "index", "episode_index", "frame_index", "timestamp", "task_index", "action",
        "observation.state", "observation.images.cam_high", "observation.images.cam_high_depth",
        "rope_action")}
    for e in range(n_episodes):
        for k in range(n):
            cols["index"].append(e * n + k)
            cols["episode_index"].append(e)
            cols["frame_index"].append(k)
            cols["timestamp"].append(k / 30.0)
            cols["task_index"].append(0)
            cols["action"].append([0.0] * 14)
            cols["observation.state"].append([0.0] * 14)
            cols["observation.images.cam_high"].append({"bytes": color_png[k], "path": None})
            cols["observation.images.cam_high_depth"].append({"bytes": depth_png[k],
                                                               "path": None})
            a = ep.actions[k] if k < n - 1 else {
                "left_active": False, "left_index": 0, "left_delta": [0, 0],
                "right_active": False, "right_index": 0, "right_delta": [0, 0]}
            cols["rope_action"].append([float(a["left_active"]), a["left_index"],
                                        *a["left_delta"], float(a["right_active"]),
                                        a["right_index"], *a["right_delta"]])
    types = {
        "index": pa.int64(), "episode_index": pa.int64(), "frame_index": pa.int64(),
        "timestamp": pa.float32(), "task_index": pa.int64(),
        "action": pa.list_(pa.float32(), 14), "observation.state": pa.list_(pa.float32(), 14),
        "observation.images.cam_high": img_type, "observation.images.cam_high_depth": img_type,
        "rope_action": pa.list_(pa.float32(), 8),
    }
    if not depth:
        del cols["observation.images.cam_high_depth"]
    episodes_meta: dict[str, list] = {"episode_index": list(range(n_episodes)),
                                      "length": [n] * n_episodes}
    if video:
        del cols["observation.images.cam_high"]
        vkey = "observation.images.cam_high"
        # two blank frames before each episode: a reader ignoring from_timestamp sees no rope
        blank = np.full_like(ep.colors[0], 128)
        write_mp4(root / "videos" / vkey / "chunk-000" / "file-000.mp4",
                  [c for _ in range(n_episodes) for c in [blank, blank, *ep.colors]], fps=30)
        episodes_meta[f"videos/{vkey}/chunk_index"] = [0] * n_episodes
        episodes_meta[f"videos/{vkey}/file_index"] = [0] * n_episodes
        episodes_meta[f"videos/{vkey}/from_timestamp"] = [
            (e * (n + 2) + 2) / 30.0 for e in range(n_episodes)]
    table = pa.table({k: pa.array(v, type=types[k]) for k, v in cols.items()})
    (root / "data" / "chunk-000").mkdir(parents=True)
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    pq.write_table(table, root / "data" / "chunk-000" / "file-000.parquet", row_group_size=n)
    pq.write_table(pa.table(episodes_meta),
                   root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    img = {"dtype": "video" if video else "image", "shape": [480, 640, 3],
           "names": ["height", "width", "channels"]}
    features = {
        "observation.images.cam_high": img,
        "action": {"dtype": "float32", "shape": [14], "names": None},
        "observation.state": {"dtype": "float32", "shape": [14], "names": None},
        "rope_action": {"dtype": "float32", "shape": [8], "names": [
            "left_active", "left_index", "left_dx", "left_dy",
            "right_active", "right_index", "right_dx", "right_dy"]},
        **{k: {"dtype": "int64", "shape": [1], "names": None}
           for k in ("index", "episode_index", "frame_index", "task_index")},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    }
    if depth:
        features["observation.images.cam_high_depth"] = {
            "dtype": "image", "shape": [480, 640, 1], "names": ["height", "width", "channels"]}
    info = {"codebase_version": "v3.0", "robot_type": "trossen_ai_stationary", "fps": 30,
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
            "total_episodes": n_episodes, "total_frames": n * n_episodes, "chunks_size": 1000,
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "features": features}
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=2))
    ep.camera.to_json(root / "meta" / "camera.json")
    return root


def write_rosbag(bag: Path, ep: RenderedEpisode, *, depth_topic: bool = True,
                 bgr: bool = False, float_depth: bool = False, compressed: bool = False) -> Path:
    """A ROS 2 MCAP bag: RealSense topics with a motion frame between rest frames, actions."""
    import json

    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    Header, Time = T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"]
    Image, Info, String = (T["sensor_msgs/msg/Image"], T["sensor_msgs/msg/CameraInfo"],
                           T["std_msgs/msg/String"])
    RoI = T["sensor_msgs/msg/RegionOfInterest"]
    cam = ep.camera
    ns = "/camera/camera"

    def hdr(t: float, frame: str) -> object:
        sec = int(t)
        return Header(stamp=Time(sec=sec, nanosec=int(round((t - sec) * 1e9))), frame_id=frame)

    def color_msg(img: np.ndarray, t: float) -> object:
        if compressed:
            from dlo_data.ingest.images import encode_jpeg

            return T["sensor_msgs/msg/CompressedImage"](
                header=hdr(t, "color"), format="jpeg",
                data=np.frombuffer(encode_jpeg(img), np.uint8))
        data = img[:, :, ::-1] if bgr else img
        return Image(header=hdr(t, "color"), height=img.shape[0], width=img.shape[1],
                     encoding="bgr8" if bgr else "rgb8", is_bigendian=0, step=img.shape[1] * 3,
                     data=np.ascontiguousarray(data).reshape(-1))

    def depth_msg(d: np.ndarray, t: float) -> object:
        if float_depth:
            m = (d.astype(np.float32) * np.float32(cam.depth_scale))
            return Image(header=hdr(t, "color"), height=d.shape[0], width=d.shape[1],
                         encoding="32FC1", is_bigendian=0, step=d.shape[1] * 4,
                         data=m.reshape(-1).view(np.uint8))
        return Image(header=hdr(t, "color"), height=d.shape[0], width=d.shape[1],
                     encoding="16UC1", is_bigendian=0, step=d.shape[1] * 2,
                     data=np.ascontiguousarray(d).reshape(-1).view(np.uint8))

    info = Info(header=hdr(0.5, "color"), height=cam.height, width=cam.width,
                distortion_model="plumb_bob", d=np.zeros(5),
                k=np.array([cam.fx, 0, cam.cx, 0, cam.fy, cam.cy, 0, 0, 1], dtype=np.float64),
                r=np.eye(3).reshape(-1), p=np.zeros(12), binning_x=0, binning_y=0,
                roi=RoI(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        color_type = "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"
        c_col = w.add_connection(f"{ns}/color/image_raw" + ("/compressed" if compressed else ""),
                                 color_type, typestore=ts)
        c_dep = w.add_connection(f"{ns}/aligned_depth_to_color/image_raw",
                                 "sensor_msgs/msg/Image", typestore=ts) if depth_topic else None
        c_inf = w.add_connection(f"{ns}/color/camera_info", "sensor_msgs/msg/CameraInfo",
                                 typestore=ts)
        c_act = w.add_connection("/rope/action", "std_msgs/msg/String", typestore=ts)

        def put(con, t, msg, typ):
            w.write(con, int(round(t * 1e9)), ts.serialize_cdr(msg, typ))

        put(c_inf, 0.5, info, "sensor_msgs/msg/CameraInfo")
        n = len(ep.colors)
        for k in range(n):
            t = 1.0 + 2.0 * k
            put(c_col, t, color_msg(ep.colors[k], t), color_type)
            if c_dep is not None:
                put(c_dep, t + 0.001, depth_msg(ep.depths[k], t), "sensor_msgs/msg/Image")
            if k < n - 1:
                put(c_act, t + 0.1, String(data=json.dumps(ep.actions[k])),
                    "std_msgs/msg/String")
                tm = t + 1.0  # the rope moving: a frame that is not a rest state
                put(c_col, tm, color_msg(ep.colors[k + 1][::-1].copy(), tm), color_type)
    (bag / "camera.json").write_text(json.dumps(
        {"T_table_from_camera": cam.T_table_from_camera.tolist()}))
    return bag


def write_mp4(path: Path, frames: list[np.ndarray], *, fps: int = 30) -> None:
    """H.264 (near-lossless, crf 10) MP4 of RGB frames, written with PyAV."""
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), mode="w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.width, stream.height = frames[0].shape[1], frames[0].shape[0]
        stream.pix_fmt = "yuv420p"
        stream.options = {"crf": "10"}
        for img in frames:
            for pkt in stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                container.mux(pkt)
        for pkt in stream.encode():
            container.mux(pkt)
