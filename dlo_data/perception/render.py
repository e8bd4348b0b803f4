"""Ground-truth renderer: a rope state (N, 3) -> a realistic RGB-D frame, numpy only.

Feeds the tests and the accuracy benchmark with frames whose true state is known. The rope is a
tube of the rope's radius around the polyline p0..p(N-1) (capsules, so the ends are round caps);
rays are cast per pixel against the table plane z = 0, the capsules and optional gripper fingers,
nearest hit wins (a z-buffer, so self-crossings occlude correctly). Colour: textured table,
Lambert + specular shading, soft contact shadow, sensor noise, 2x supersampling. Depth: camera z,
noise with RMS `camera.depth_noise_k * z^2` (partly spatially correlated as stereo depth is),
dropouts at depth edges, quantised to uint16 counts of `camera.depth_scale`. Lens distortion is not
rendered (an ideal pinhole).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dlo_data.perception.camera import CameraModel


@dataclass(frozen=True)
class Scene:
    """Appearance of everything but the rope's shape; colours are linear RGB in [0, 1]."""

    rope_radius: float = 0.005
    rope_color: tuple[float, float, float] = (0.05, 0.12, 0.45)  # blue
    table_color: tuple[float, float, float] = (0.72, 0.70, 0.66)  # light grey-beige
    table_texture: float = 0.06  # amplitude of the wood-like texture
    gripper_color: tuple[float, float, float] = (0.18, 0.18, 0.2)
    light_dir: tuple[float, float, float] = (0.3, -0.4, 1.0)  # towards the light, table frame
    ambient: float = 0.35
    specular: float = 0.25
    color_noise: float = 0.01
    depth_noise: bool = True
    dropout: float = 0.003  # share of random invalid depth pixels
    edge_dropout: float = 0.4  # probability a pixel at a depth edge is invalid
    supersample: int = 2
    texture_seed: int = 0
    # the robustness set (robustness.py): strong wood grain, tinted light, a lighting gradient
    grain: float = 0.0  # darkening of the grain's dark lines (0 = none, 0.6 = strong wood)
    grain_period_m: float = 0.012  # spacing of the grain lines
    grain_angle: float = 0.0  # direction the grain runs, radians about the table's z
    light_tint: tuple[float, float, float] = (1.0, 1.0, 1.0)  # colour of the light
    light_gradient: float = 0.0  # brightness change, image centre to edge (0.1: +/-10 %)
    gradient_angle: float = 0.0  # image-plane direction of that change, radians


SCENES: dict[str, Scene] = {
    "blue_on_wood": Scene(),
    "white_on_dark": Scene(rope_color=(0.80, 0.80, 0.78), table_color=(0.12, 0.12, 0.13)),
    "red_on_beige": Scene(rope_color=(0.55, 0.06, 0.05), table_color=(0.80, 0.72, 0.58)),
    "black_on_light": Scene(rope_color=(0.04, 0.04, 0.04), table_color=(0.85, 0.85, 0.85),
                            table_texture=0.03),
}


@dataclass(frozen=True)
class Gripper:
    """Two parallel fingers (boxes) closing on the rope at `position` (table frame, m)."""

    position: tuple[float, float, float]
    yaw: float = 0.0  # closing direction, radians about z
    finger_size: tuple[float, float, float] = (0.012, 0.02, 0.06)  # along closing, across, height
    opening: float = 0.012  # gap between the fingers' inner faces
    body_height: float = 0.08  # body box above the fingers


@dataclass
class RenderedFrame:
    color: np.ndarray  # (H, W, 3) uint8 sRGB
    depth: np.ndarray  # (H, W) uint16 counts of camera.depth_scale; 0 = invalid
    mask: np.ndarray  # (H, W) bool: pixel centre sees the rope
    camera: CameraModel
    state: np.ndarray  # (N, 3) float32 the frame was rendered from
    meta: dict = field(default_factory=dict)


def _capsule_hits(ro, rd, a, b, r):
    """Ray parameter of the first hit of unit rays rd (M, 3) from ro on capsule a-b (inf: miss)."""
    ba = b - a
    oa = ro - a
    baba = float(ba @ ba)
    bard = rd @ ba
    baoa = float(ba @ oa)
    rdoa = rd @ oa
    oaoa = float(oa @ oa)
    qa = baba - bard * bard
    qb = baba * rdoa - baoa * bard
    qc = baba * oaoa - baoa * baoa - r * r * baba
    h = qb * qb - qa * qc
    t = np.full(len(rd), np.inf)
    ok = h >= 0
    with np.errstate(invalid="ignore", divide="ignore"):
        tb = (-qb - np.sqrt(np.where(ok, h, 0))) / qa
    y = baoa + tb * bard
    body = ok & (y > 0) & (y < baba) & (tb > 0)
    t[body] = tb[body]
    # caps: the sphere at whichever end the body test fell beyond
    rest = ok & ~body
    oc = np.where((y <= 0)[:, None], oa[None, :], (ro - b)[None, :])
    sb = np.einsum("ij,ij->i", rd, oc)
    sc = np.einsum("ij,ij->i", oc, oc) - r * r
    sh = sb * sb - sc
    cap = rest & (sh > 0)
    tc = -sb - np.sqrt(np.where(cap, sh, 0))
    cap &= tc > 0
    t[cap] = tc[cap]
    return t


def _box_hits(ro, rd, lo, hi):
    """Ray parameter of the entry into an axis-aligned box (inf = miss); rays in the box frame."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / np.where(np.abs(rd) < 1e-12, 1e-12, rd)
        t0 = (lo - ro) * inv
        t1 = (hi - ro) * inv
    tmin = np.minimum(t0, t1).max(axis=1)
    tmax = np.maximum(t0, t1).min(axis=1)
    hit = (tmax >= tmin) & (tmin > 0)
    return np.where(hit, tmin, np.inf), np.argmax(np.minimum(t0, t1), axis=1)


def _value_noise(xy: np.ndarray, scale: float, seed: int) -> np.ndarray:
    """Smooth noise in [-1, 1] on table coordinates, `scale` metres per lattice cell."""
    grid = np.random.default_rng(seed).uniform(-1, 1, size=(64, 64))
    c = (xy / scale) % 64
    i = np.floor(c).astype(np.int64)
    f = c - i
    i0, i1 = i[:, 0] % 64, i[:, 1] % 64
    j0, j1 = (i0 + 1) % 64, (i1 + 1) % 64
    g00, g10 = grid[i0, i1], grid[j0, i1]
    g01, g11 = grid[i0, j1], grid[j0, j1]
    fx, fy = f[:, 0], f[:, 1]
    return (g00 * (1 - fx) + g10 * fx) * (1 - fy) + (g01 * (1 - fx) + g11 * fx) * fy


def _grain_lines(xy: np.ndarray, sc: Scene) -> np.ndarray:
    """Wood grain in [0, 1]: thin wavy dark lines (1 on a line), some a rope's width and long."""
    c, s = np.cos(sc.grain_angle), np.sin(sc.grain_angle)
    across = xy @ np.array([-s, c])
    along = xy @ np.array([c, s])
    warp = 0.6 * _value_noise(np.column_stack([along, across]), 0.08, sc.texture_seed + 2)
    phase = across / sc.grain_period_m + warp + 0.25 * _value_noise(xy, 0.01, sc.texture_seed + 3)
    line = np.cos(2 * np.pi * phase)
    width = 0.5 + 0.5 * _value_noise(np.column_stack([along * 0.3, across]), 0.05,
                                     sc.texture_seed + 4)  # lines thicken and fade
    return np.clip((line - (1 - 0.6 * width)) / (0.6 * width + 1e-6), 0, 1) ** 0.7


_TABLE_CACHE: dict = {}


class _Tracer:
    """Casts rays through arbitrary sub-pixel positions against table, rope and grippers."""

    def __init__(self, state: np.ndarray, camera: CameraModel, scene: Scene,
                 grippers: tuple[Gripper, ...]) -> None:
        self.cam, self.scene = camera, scene
        self.pts = np.asarray(state, dtype=np.float64)
        self.ro = camera.origin
        r = scene.rope_radius
        uv, z = camera.project(self.pts)
        f = max(camera.fx, camera.fy)
        self.caps = []  # (a, b, s0, length, u0, u1, v0, v1)
        s0 = 0.0
        for k in range(len(self.pts) - 1):
            a, b = self.pts[k], self.pts[k + 1]
            rad = r * f / max(min(z[k], z[k + 1]) - r, 1e-3) + 2
            box = (min(uv[k, 0], uv[k + 1, 0]) - rad, max(uv[k, 0], uv[k + 1, 0]) + rad,
                   min(uv[k, 1], uv[k + 1, 1]) - rad, max(uv[k, 1], uv[k + 1, 1]) + rad)
            length = float(np.linalg.norm(b - a))
            self.caps.append((a, b, s0, length, *box))
            s0 += length
        self.boxes = []  # (Rz, centre, lo, hi, u0, u1, v0, v1)
        for g in grippers:
            c, s_ = np.cos(g.yaw), np.sin(g.yaw)
            Rz = np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1.0]])
            gp = np.asarray(g.position, dtype=np.float64)
            fx_, fy_, fz_ = g.finger_size
            half = g.opening / 2
            floor = -gp[2]  # fingers stop at the table
            for lo, hi in (
                ((half, -fy_ / 2, max(-r, floor)), (half + fx_, fy_ / 2, fz_)),
                ((-half - fx_, -fy_ / 2, max(-r, floor)), (-half, fy_ / 2, fz_)),
                ((-half - fx_, -fy_, fz_), (half + fx_, fy_, fz_ + g.body_height)),
            ):
                lo, hi = np.asarray(lo), np.asarray(hi)
                corners = np.array([[x, y, zz] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                                    for zz in (lo[2], hi[2])]) @ Rz.T + gp
                cuv, _ = camera.project(corners)
                self.boxes.append((Rz, gp, lo, hi, cuv[:, 0].min() - 2, cuv[:, 0].max() + 2,
                                   cuv[:, 1].min() - 2, cuv[:, 1].max() + 2))

    def trace(self, uv: np.ndarray, grid: tuple[int, int] | None = None):
        """Hits for pixel positions uv (M, 2); `grid=(H, W)` says uv is a full row-major grid."""
        d = self.cam.rays(uv)
        dn = np.linalg.norm(d, axis=1)
        rd = d / dn[:, None]
        ro = self.ro
        M = len(rd)
        with np.errstate(divide="ignore"):
            tbuf = np.where(rd[:, 2] < -1e-9, -ro[2] / rd[:, 2], np.inf)
        kind = np.zeros(M, dtype=np.int8)  # 0 table, 1 rope, 2 gripper
        normal = np.zeros((M, 3))
        normal[:, 2] = 1.0
        rope_s = np.zeros(M)

        def select(u0, u1, v0, v1):
            if grid is not None:
                H, W = grid
                iu0, iu1 = max(int(np.floor(u0)), 0), min(int(np.ceil(u1)) + 1, W)
                iv0, iv1 = max(int(np.floor(v0)), 0), min(int(np.ceil(v1)) + 1, H)
                if iu0 >= iu1 or iv0 >= iv1:
                    return None
                return (np.arange(iv0, iv1)[:, None] * W + np.arange(iu0, iu1)[None, :]).ravel()
            inside = (uv[:, 0] >= u0) & (uv[:, 0] <= u1) & (uv[:, 1] >= v0) & (uv[:, 1] <= v1)
            idx = np.flatnonzero(inside)
            return idx if len(idx) else None

        r = self.scene.rope_radius
        for a, b, s0, length, *box in self.caps:
            idx = select(*box)
            if idx is None:
                continue
            t = _capsule_hits(ro, rd[idx], a, b, r)
            near = t < tbuf[idx]
            if not near.any():
                continue
            idx, t = idx[near], t[near]
            tbuf[idx] = t
            kind[idx] = 1
            p = ro + rd[idx] * t[:, None]
            ba = b - a
            w = np.clip((p - a) @ ba / float(ba @ ba), 0, 1)
            nrm = p - (a + w[:, None] * ba)
            normal[idx] = nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
            rope_s[idx] = s0 + w * length
        for Rz, gp, lo, hi, *box in self.boxes:
            idx = select(*box)
            if idx is None:
                continue
            t, axis = _box_hits((ro - gp) @ Rz, rd[idx] @ Rz, lo, hi)
            near = t < tbuf[idx]
            idx, t, axis = idx[near], t[near], axis[near]
            tbuf[idx] = t
            kind[idx] = 2
            nb = np.zeros((len(idx), 3))
            nb[np.arange(len(idx)), axis] = -np.sign((rd[idx] @ Rz)[np.arange(len(idx)), axis])
            normal[idx] = nb @ Rz.T
        return tbuf, kind, normal, rope_s, rd, dn

    def shade(self, tbuf, kind, normal, rope_s, rd, table_albedo=None) -> np.ndarray:
        """Linear RGB (M, 3) of the hits; `table_albedo` (M, 3) skips the texture lookup."""
        sc = self.scene
        hit = self.ro + rd * np.where(np.isfinite(tbuf), tbuf, 0)[:, None]
        albedo = np.empty((len(rd), 3))
        tab = kind == 0
        if table_albedo is not None:
            albedo[tab] = table_albedo[tab]
        elif tab.any():
            xy = hit[tab, :2]
            grain = np.sin(xy[:, 0] * 260.0 + 6.0 * _value_noise(xy, 0.05, sc.texture_seed))
            blotch = _value_noise(xy, 0.02, sc.texture_seed + 1)
            shade = 1.0 + sc.table_texture * (0.6 * grain + 0.8 * blotch)
            if sc.grain > 0:
                shade *= 1.0 - sc.grain * _grain_lines(xy, sc)
            albedo[tab] = np.asarray(sc.table_color)[None, :] * shade[:, None]
        rope = kind == 1
        braid = 1.0 + 0.06 * np.sin(rope_s[rope] * 2 * np.pi / 0.006)
        albedo[rope] = np.asarray(sc.rope_color)[None, :] * braid[:, None]
        albedo[kind == 2] = sc.gripper_color
        L = np.asarray(sc.light_dir, dtype=np.float64)
        L /= np.linalg.norm(L)
        lam = np.clip(normal @ L, 0, 1)
        half_v = L[None, :] - rd
        half_v /= np.linalg.norm(half_v, axis=1, keepdims=True)
        spec = np.where(kind > 0, np.clip(np.einsum("ij,ij->i", normal, half_v), 0, 1) ** 40, 0)
        return albedo * (sc.ambient + (1 - sc.ambient) * lam)[:, None] + sc.specular * spec[:, None]


def render(
    state: np.ndarray,
    camera: CameraModel,
    scene: Scene | None = None,
    *,
    grippers: tuple[Gripper, ...] = (),
    seed: int | None = 0,
) -> RenderedFrame:
    """Render rope state (N, 3) (table frame, m) as the camera sees it; see the module docstring.

    Pixels on a silhouette edge are supersampled (`scene.supersample`^2 rays), the rest get one ray.
    """
    from scipy.ndimage import binary_dilation, distance_transform_edt, gaussian_filter

    scene = scene or Scene()
    rng = np.random.default_rng(seed)
    H, W = camera.height, camera.width
    tracer = _Tracer(state, camera, scene, grippers)
    uu, vv = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    uv = np.column_stack([uu.ravel(), vv.ravel()])
    tbuf, kind, normal, rope_s, rd, dn = tracer.trace(uv, grid=(H, W))
    key = (camera.fx, camera.fy, camera.cx, camera.cy, W, H,
           camera.T_table_from_camera.tobytes(), scene)
    if key not in _TABLE_CACHE:
        _TABLE_CACHE.clear()  # one camera and scene at a time is the common case
        empty = _Tracer(np.zeros((0, 3)), camera, scene, ())
        tt, tk, tn, ts, trd, _ = empty.trace(uv, grid=(H, W))
        _TABLE_CACHE[key] = empty.shade(tt, tk, tn, ts, trd)  # lit table = albedo x const
        L = np.asarray(scene.light_dir, dtype=np.float64)
        _TABLE_CACHE[key] /= scene.ambient + (1 - scene.ambient) * max(L[2] / np.linalg.norm(L), 0)
    img = tracer.shade(tbuf, kind, normal, rope_s, rd, _TABLE_CACHE[key]).reshape(H, W, 3)
    kmap = kind.reshape(H, W)

    ss = max(1, int(scene.supersample))
    if ss > 1:
        edge = binary_dilation(kmap != np.roll(kmap, 1, 0)) | binary_dilation(
            kmap != np.roll(kmap, 1, 1))
        ev, eu = np.nonzero(edge)
        offs = (np.arange(ss) + 0.5) / ss - 0.5
        ou, ov = np.meshgrid(offs, offs)
        sub = np.column_stack([(eu[:, None] + ou.ravel()[None, :]).ravel(),
                               (ev[:, None] + ov.ravel()[None, :]).ravel()])
        st, sk, sn, sr, srd, _ = tracer.trace(sub)
        col = tracer.shade(st, sk, sn, sr, srd).reshape(len(eu), ss * ss, 3).mean(axis=1)
        img[ev, eu] = col

    # soft contact shadow on the table around the rope and gripper, light falloff to the corners
    occ = kmap > 0
    if occ.any():
        dist = distance_transform_edt(~occ)
        img *= (1 - 0.25 * np.exp(-dist / 4.0) * (kmap == 0))[..., None]
    ramp = 1.0 - 0.3 * ((uu - W / 2) ** 2 + (vv - H / 2) ** 2) / (W * W)
    if scene.light_gradient:
        along = ((uu - W / 2) * np.cos(scene.gradient_angle)
                 + (vv - H / 2) * np.sin(scene.gradient_angle)) / (W / 2)
        ramp = ramp * (1.0 + scene.light_gradient * along)
    img *= ramp[..., None] * np.asarray(scene.light_tint)[None, None, :]
    img = img + rng.normal(0, scene.color_noise, img.shape)
    lin = np.clip(img, 0, None)
    srgb = np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * lin ** (1 / 2.4) - 0.055)
    color = np.clip(srgb * 255 + 0.5, 0, 255).astype(np.uint8)

    # --- depth: camera z of the nearest hit (camera-frame rays have z = 1) ---
    zc = (tbuf / dn).reshape(H, W)
    valid = np.isfinite(zc)
    zc = np.where(valid, zc, 0.0)
    if scene.depth_noise:
        sigma = camera.depth_noise_k * zc**2
        white = rng.normal(0, 1, zc.shape)
        smooth = gaussian_filter(rng.normal(0, 1, zc.shape), 1.5)
        smooth /= max(float(smooth.std()), 1e-9)
        zc = zc + sigma * (0.6 * white + 0.8 * smooth)
        gy, gx = np.gradient(np.where(valid, zc, 0.0))
        jump = np.hypot(gx, gy) > 0.01
        valid &= ~(jump & (rng.random(zc.shape) < scene.edge_dropout))
        valid &= rng.random(zc.shape) >= scene.dropout
    counts = np.round(zc / camera.depth_scale)
    depth = np.where(valid, np.clip(counts, 0, 65535), 0).astype(np.uint16)
    return RenderedFrame(
        color=color, depth=depth, mask=kmap == 1, camera=camera,
        state=np.asarray(state, dtype=np.float32), meta={"grippers": len(grippers)},
    )
