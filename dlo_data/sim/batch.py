"""The batched runner: W worlds stepping in one captured graph, each with its own episode.

The host's only jobs are to load episodes into free worlds, launch frames, and every few frames
read the per-world phase to harvest finished episodes and recycle failed ones. All per-substep
work (grasp drive, collision, VBD) and per-frame work (settle test, health test, phase machine,
recording) runs on the device; on CUDA (and on CPU, where Warp supports it) one frame is a
captured graph, so a frame costs one launch.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from dlo_data.sim.phases import (  # noqa: F401 - the host's names for the codes, kept here too
    DONE,
    FAILED,
    FAULT_NAMES,
    IDLE,
    INIT_SETTLE,
    MANIP,
    SETTLE,
    fault_text,
)
from dlo_data.sim.recipe import Recipe
from dlo_data.sim.world import World, build_world


@dataclass
class EpisodeLoad:
    """What the device needs to run one episode: rope poses (N, 7) and the T actions."""

    poses: np.ndarray  # (N, 7) float32: position + quaternion (x, y, z, w) per segment
    active: np.ndarray  # (T, 2) bool
    index: np.ndarray  # (T, 2) int
    delta: np.ndarray  # (T, 2, 2) float32


@dataclass
class Harvest:
    """A finished world's recorded episode, copied back to the host."""

    states: np.ndarray  # (T+1, N, 3) float32
    frames: np.ndarray  # (T+1,) int32 frame clock at each record
    settle_frames: np.ndarray  # (T,) int32
    timed_out: np.ndarray  # (T,) bool
    max_motion: np.ndarray  # (T,) float32
    release_pos: np.ndarray  # (T, 2, 3) float32
    settled_pos: np.ndarray  # (T, 2, 3) float32


@dataclass
class Timing:
    """Seconds spent loading/compiling kernels and capturing the frame graph; frames run."""

    compile_seconds: float = 0.0
    capture_seconds: float = 0.0
    frames: int = 0


class BatchRunner:
    """W ropes, each running its own episode through the device phase machine."""

    def __init__(self, recipe: Recipe, n_worlds: int, device: str, use_graph: bool = True):
        import warp as wp

        self.wp = wp
        self.recipe = recipe
        self.device = wp.get_device(device)
        self.n_worlds = n_worlds
        self.n = recipe.rope.segments
        self.t = recipe.transitions
        self.timing = Timing()
        self.world: World = build_world(recipe, n_worlds, str(self.device))
        self._alloc()
        self._kernels()
        self.graph = None
        if use_graph:
            self._capture()

    # -- setup -----------------------------------------------------------------------------
    def _alloc(self) -> None:
        wp, d, w, n, t = self.wp, self.device, self.n_worlds, self.n, self.t
        z = wp.zeros
        self.phase = z(w, dtype=wp.int32, device=d)
        self.frame = z(w, dtype=wp.int32, device=d)
        self.clock = z(w, dtype=wp.int32, device=d)
        self.step = z(w, dtype=wp.int32, device=d)
        self.quiet = z(w, dtype=wp.int32, device=d)
        self.motion = z(w, dtype=wp.float32, device=d)
        self.fault = z(w, dtype=wp.int32, device=d)
        self.snap = z(w, dtype=wp.int32, device=d)
        self.record_slot = z(w, dtype=wp.int32, device=d)
        self.world_mask = z(w + 1, dtype=wp.bool, device=d)
        self.grasp_body = wp.full((w, 2), -1, dtype=wp.int32, device=d)
        self.grasp_p0 = z((w, 2), dtype=wp.vec3, device=d)
        self.grasp_q0 = z((w, 2), dtype=wp.quat, device=d)
        self.grasp_delta = z((w, 2), dtype=wp.vec2, device=d)
        self.act_active = z((w, t, 2), dtype=wp.int32, device=d)
        self.act_index = z((w, t, 2), dtype=wp.int32, device=d)
        self.act_delta = z((w, t, 2), dtype=wp.vec2, device=d)
        self.ref_pos = z(w * n, dtype=wp.vec3, device=d)
        self.last_pos = z(w * n, dtype=wp.vec3, device=d)
        self.rec_pos = z((w, t + 1, n), dtype=wp.vec3, device=d)
        self.rec_frame = z((w, t + 1), dtype=wp.int32, device=d)
        self.settle_frames = z((w, t), dtype=wp.int32, device=d)
        self.timed_out = z((w, t), dtype=wp.int32, device=d)
        self.max_motion = z((w, t), dtype=wp.float32, device=d)
        self.release_pos = z((w, t, 2), dtype=wp.vec3, device=d)
        self.settled_pos = z((w, t, 2), dtype=wp.vec3, device=d)

    def _kernels(self) -> None:
        """Load (compile on first use) our kernels so the compile time is measured apart."""
        from dlo_data.sim import kernels

        self.k = kernels
        t0 = time.perf_counter()
        self.wp.load_module(kernels, device=self.device)
        self.timing.compile_seconds += time.perf_counter() - t0

    def _capture(self) -> None:
        wp = self.wp
        t0 = time.perf_counter()
        self._frame()  # warm-up: compiles/loads every module the frame touches
        self.timing.compile_seconds += time.perf_counter() - t0
        t0 = time.perf_counter()
        try:
            with wp.ScopedCapture(device=self.device) as cap:
                self._frame()
            self.graph = cap.graph
        except Exception:  # a backend without graph support: launch kernels one by one
            self.graph = None
        self.timing.capture_seconds = time.perf_counter() - t0

    # -- one frame ---------------------------------------------------------------------------
    def _frame(self) -> None:
        wp, k, r, wld = self.wp, self.k, self.recipe, self.world
        g = r.grasp
        s = r.solver
        dt = s.frame_dt / s.substeps
        for sub in range(s.substeps):
            st0, st1 = wld.state_0, wld.state_1
            wp.launch(
                k.drive_grasp,
                dim=(self.n_worlds, 2),
                inputs=[
                    self.phase, self.frame, self.grasp_body, self.grasp_p0, self.grasp_q0,
                    self.grasp_delta, (sub + 1) / s.substeps, s.frame_dt, g.lift_height,
                    g.lift_time, g.move_time, g.lower_time,
                    st0.body_q, st1.body_q, st0.body_qd, st1.body_qd,
                ],
                device=self.device,
            )
            st0.clear_forces()
            if sub % s.collide_every == 0:
                wld.pipeline.collide(st0, wld.contacts)
            wld.solver.step(st0, st1, wld.control, wld.contacts, dt)
            wld.state_0, wld.state_1 = st1, st0
        body_q = wld.state_0.body_q
        h = r.health
        wp.launch(
            k.measure,
            dim=self.n_worlds * self.n,
            inputs=[
                body_q, self.phase, self.ref_pos, self.last_pos, self.n,
                r.rope.segment_length, h.max_spacing_ratio, h.min_z, h.max_radius, h.max_step,
                self.motion, self.fault,
            ],
            device=self.device,
        )
        st = r.settle
        wp.launch(
            k.advance_phase,
            dim=self.n_worlds,
            inputs=[
                body_q, wld.model.body_flags, self.act_active, self.act_index, self.act_delta,
                self.n, self.t, r.manip_frames, st.window_frames, st.motion_threshold,
                st.quiet_windows, st.max_frames,
                self.phase, self.frame, self.clock, self.step, self.quiet, self.motion,
                self.fault, self.snap, self.record_slot, self.grasp_body, self.grasp_p0,
                self.grasp_q0, self.grasp_delta, self.rec_frame, self.settle_frames,
                self.timed_out, self.max_motion, self.release_pos, self.settled_pos,
            ],
            device=self.device,
        )
        wp.launch(
            k.snap_and_record,
            dim=self.n_worlds * self.n,
            inputs=[body_q, self.n, self.snap, self.record_slot, self.ref_pos, self.rec_pos],
            device=self.device,
        )
        import newton

        wld.solver.notify_model_changed(newton.ModelFlags.BODY_PROPERTIES)

    def run_frames(self, count: int) -> None:
        """Advance every world by `count` frames (1/fps simulated seconds each)."""
        for _ in range(count):
            if self.graph is not None:
                self.wp.capture_launch(self.graph)
            else:
                self._frame()
        self.timing.frames += count

    # -- host side ---------------------------------------------------------------------------
    def phases(self) -> np.ndarray:
        return self.phase.numpy()

    def steps(self) -> np.ndarray:
        return self.step.numpy()

    def faults(self) -> np.ndarray:
        return self.fault.numpy()

    def load(self, worlds: list[int], episodes: list[EpisodeLoad]) -> None:
        """Put fresh episodes into the given worlds; they start with the initial settle."""
        wp, d = self.wp, self.device
        if not worlds:
            return
        m = len(worlds)
        poses = np.stack([e.poses for e in episodes]).astype(np.float32)
        active = np.stack([e.active for e in episodes]).astype(np.int32)
        index = np.stack([e.index for e in episodes]).astype(np.int32)
        delta = np.stack([e.delta for e in episodes]).astype(np.float32)
        w_arr = wp.array(np.asarray(worlds, dtype=np.int32), dtype=wp.int32, device=d)
        st0, st1 = self.world.state_0, self.world.state_1
        wp.launch(
            self.k.load_worlds,
            dim=(m, self.n),
            inputs=[
                w_arr,
                wp.array(poses, dtype=wp.transform, device=d),
                wp.array(active, dtype=wp.int32, device=d),
                wp.array(index, dtype=wp.int32, device=d),
                wp.array(delta, dtype=wp.vec2, device=d),
                self.n, self.t, st0.body_q, st1.body_q, st0.body_qd, st1.body_qd,
                self.world.model.body_flags, self.ref_pos, self.last_pos,
                self.act_active, self.act_index, self.act_delta,
            ],
            device=d,
        )
        self._start(w_arr, INIT_SETTLE)

    def park(self, worlds: list[int]) -> None:
        """Stop worlds that have no more work (they keep their rope but are not recorded)."""
        if worlds:
            w_arr = self.wp.array(np.asarray(worlds, dtype=np.int32), dtype=self.wp.int32,
                                  device=self.device)
            self._start(w_arr, IDLE)

    def _start(self, w_arr, new_phase: int) -> None:
        import newton

        wp = self.wp
        self.world_mask.zero_()
        wp.launch(
            self.k.start_worlds,
            dim=w_arr.shape[0],
            inputs=[
                w_arr, new_phase, self.phase, self.frame, self.clock, self.step, self.quiet,
                self.motion, self.fault, self.grasp_body, self.world_mask,
            ],
            device=self.device,
        )
        self.world.solver.notify_model_changed(newton.ModelFlags.BODY_PROPERTIES)
        self.world.solver.reset(self.world.state_0, self.world_mask, flags=0)
        self.world.pipeline.reset_contact_matching(self.world_mask)

    def harvest(self, w: int) -> Harvest:
        """Copy one finished world's records to the host."""
        return Harvest(
            states=self.rec_pos[w].numpy().astype(np.float32),
            frames=self.rec_frame[w].numpy(),
            settle_frames=self.settle_frames[w].numpy(),
            timed_out=self.timed_out[w].numpy().astype(bool),
            max_motion=self.max_motion[w].numpy(),
            release_pos=self.release_pos[w].numpy(),
            settled_pos=self.settled_pos[w].numpy(),
        )
