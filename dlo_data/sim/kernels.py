"""Warp kernels of the per-world phase machine: grasp drive, settle/health measure, phase advance.

Every world runs its own episode on the device (settle before step 0, then per transition:
manipulate, release, settle, record), so a world that settles early starts its next action without
waiting for the others and the host only polls for finished or failed episodes.
Body b of world w is segment b - w * N (replicate lays worlds out contiguously).
"""

from __future__ import annotations

import warp as wp

from dlo_data.sim import phases

# the phase and fault codes of dlo_data/sim/phases.py (the host reads the same ones)
IDLE = wp.constant(phases.IDLE)
INIT_SETTLE = wp.constant(phases.INIT_SETTLE)
MANIP = wp.constant(phases.MANIP)
SETTLE = wp.constant(phases.SETTLE)
DONE = wp.constant(phases.DONE)
FAILED = wp.constant(phases.FAILED)

FAULT_NONFINITE = wp.constant(phases.FAULT_NONFINITE)
FAULT_BELOW_TABLE = wp.constant(phases.FAULT_BELOW_TABLE)
FAULT_FAR = wp.constant(phases.FAULT_FAR)
FAULT_STRETCH = wp.constant(phases.FAULT_STRETCH)
FAULT_JUMP = wp.constant(phases.FAULT_JUMP)

BODY_DYNAMIC = wp.constant(1)
BODY_KINEMATIC = wp.constant(2)


@wp.func
def quintic(u: float) -> float:
    """Smooth 0 -> 1 ramp with zero velocity and acceleration at both ends."""
    v = wp.clamp(u, 0.0, 1.0)
    return v * v * v * (10.0 + v * (-15.0 + 6.0 * v))


@wp.func
def grasp_offset(
    t: float,
    delta: wp.vec2,
    lift_height: float,
    lift_time: float,
    move_time: float,
    lower_time: float,
) -> wp.vec3:
    """Displacement of the grasped segment from its grasp pose at time t of the manipulation."""
    t1 = lift_time
    t2 = t1 + move_time
    t3 = t2 + lower_time
    z = 0.0
    s = 0.0
    if t < t1:
        z = lift_height * quintic(t / t1)
    elif t < t2:
        z = lift_height
        s = quintic((t - t1) / move_time)
    elif t < t3:
        z = lift_height * (1.0 - quintic((t - t2) / lower_time))
        s = 1.0
    else:
        s = 1.0
    return wp.vec3(s * delta[0], s * delta[1], z)


@wp.kernel
def drive_grasp(
    phase: wp.array(dtype=wp.int32),
    frame: wp.array(dtype=wp.int32),
    grasp_body: wp.array2d(dtype=wp.int32),
    grasp_p0: wp.array2d(dtype=wp.vec3),
    grasp_q0: wp.array2d(dtype=wp.quat),
    grasp_delta: wp.array2d(dtype=wp.vec2),
    substep_fraction: float,
    frame_dt: float,
    lift_height: float,
    lift_time: float,
    move_time: float,
    lower_time: float,
    body_q0: wp.array(dtype=wp.transform),
    body_q1: wp.array(dtype=wp.transform),
    body_qd0: wp.array(dtype=wp.spatial_vector),
    body_qd1: wp.array(dtype=wp.spatial_vector),
):
    """Write the kinematic pose of each grasped segment into both state buffers (one substep)."""
    w, h = wp.tid()
    if phase[w] != MANIP:
        return
    b = grasp_body[w, h]
    if b < 0:
        return
    t = (float(frame[w]) + substep_fraction) * frame_dt
    off = grasp_offset(t, grasp_delta[w, h], lift_height, lift_time, move_time, lower_time)
    x = wp.transform(grasp_p0[w, h] + off, grasp_q0[w, h])
    body_q0[b] = x
    body_q1[b] = x
    body_qd0[b] = wp.spatial_vector()
    body_qd1[b] = wp.spatial_vector()


@wp.kernel
def measure(
    body_q: wp.array(dtype=wp.transform),
    phase: wp.array(dtype=wp.int32),
    ref_pos: wp.array(dtype=wp.vec3),
    last_pos: wp.array(dtype=wp.vec3),
    n_segments: int,
    segment_length: float,
    max_spacing_ratio: float,
    min_z: float,
    max_radius: float,
    max_step: float,
    motion: wp.array(dtype=wp.float32),
    fault: wp.array(dtype=wp.int32),
):
    """Per segment: displacement since the settle window began, and the health tests."""
    b = wp.tid()
    w = b // n_segments
    i = b - w * n_segments
    ph = phase[w]
    if ph == IDLE or ph == DONE or ph == FAILED:
        return
    p = wp.transform_get_translation(body_q[b])
    code = 0
    if not (wp.isfinite(p[0]) and wp.isfinite(p[1]) and wp.isfinite(p[2])):
        code = code | FAULT_NONFINITE
    else:
        if p[2] < min_z:
            code = code | FAULT_BELOW_TABLE
        if wp.length(p) > max_radius:
            code = code | FAULT_FAR
        if wp.length(p - last_pos[b]) > max_step:
            code = code | FAULT_JUMP
        if i < n_segments - 1:
            pn = wp.transform_get_translation(body_q[b + 1])
            if wp.length(pn - p) > max_spacing_ratio * segment_length:
                code = code | FAULT_STRETCH
        if ph == INIT_SETTLE or ph == SETTLE:
            wp.atomic_max(motion, w, wp.length(p - ref_pos[b]))
    if code != 0:
        wp.atomic_or(fault, w, code)
    last_pos[b] = p


@wp.kernel
def advance_phase(
    body_q: wp.array(dtype=wp.transform),
    body_flags: wp.array(dtype=wp.int32),
    act_active: wp.array3d(dtype=wp.int32),
    act_index: wp.array3d(dtype=wp.int32),
    act_delta: wp.array3d(dtype=wp.vec2),
    n_segments: int,
    n_transitions: int,
    manip_frames: int,
    window_frames: int,
    motion_threshold: float,
    quiet_windows: int,
    max_settle_frames: int,
    phase: wp.array(dtype=wp.int32),
    frame: wp.array(dtype=wp.int32),
    clock: wp.array(dtype=wp.int32),
    step: wp.array(dtype=wp.int32),
    quiet: wp.array(dtype=wp.int32),
    motion: wp.array(dtype=wp.float32),
    fault: wp.array(dtype=wp.int32),
    snap: wp.array(dtype=wp.int32),
    record_slot: wp.array(dtype=wp.int32),
    grasp_body: wp.array2d(dtype=wp.int32),
    grasp_p0: wp.array2d(dtype=wp.vec3),
    grasp_q0: wp.array2d(dtype=wp.quat),
    grasp_delta: wp.array2d(dtype=wp.vec2),
    rec_frame: wp.array2d(dtype=wp.int32),
    settle_frames: wp.array2d(dtype=wp.int32),
    timed_out: wp.array2d(dtype=wp.int32),
    max_motion: wp.array2d(dtype=wp.float32),
    release_pos: wp.array3d(dtype=wp.vec3),
    settled_pos: wp.array3d(dtype=wp.vec3),
):
    """One frame of each world's phase machine (after the substeps and `measure`)."""
    w = wp.tid()
    snap[w] = 0
    record_slot[w] = -1
    ph = phase[w]
    m = motion[w]
    motion[w] = 0.0
    if ph == IDLE or ph == DONE or ph == FAILED:
        return
    if fault[w] != 0:
        phase[w] = FAILED
        for h in range(2):
            b = grasp_body[w, h]
            if b >= 0:
                body_flags[b] = BODY_DYNAMIC
        return
    clock[w] = clock[w] + 1
    f = frame[w] + 1
    frame[w] = f
    k = step[w]
    if ph == MANIP:
        if f >= manip_frames:
            for h in range(2):
                b = grasp_body[w, h]
                if b >= 0:
                    body_flags[b] = BODY_DYNAMIC
                    release_pos[w, k, h] = wp.transform_get_translation(body_q[b])
            phase[w] = SETTLE
            frame[w] = 0
            quiet[w] = 0
            snap[w] = 1
        return
    # INIT_SETTLE or SETTLE: judge at the end of each window
    if f % window_frames != 0:
        return
    snap[w] = 1
    q = quiet[w]
    if m < motion_threshold:
        q = q + 1
    else:
        q = 0
    quiet[w] = q
    rested = q >= quiet_windows
    if not rested and f < max_settle_frames:
        return
    slot = 0
    if ph == SETTLE:
        slot = k + 1
        settle_frames[w, k] = f
        max_motion[w, k] = m
        if rested:
            timed_out[w, k] = 0
        else:
            timed_out[w, k] = 1
        for h in range(2):
            b = grasp_body[w, h]
            if b >= 0:
                settled_pos[w, k, h] = wp.transform_get_translation(body_q[b])
            grasp_body[w, h] = -1
        k = k + 1
        step[w] = k
    record_slot[w] = slot
    rec_frame[w, slot] = clock[w]
    if k >= n_transitions:
        phase[w] = DONE
        return
    # grasp for transition k: the segment becomes kinematic at its current pose
    for h in range(2):
        grasp_body[w, h] = -1
        if act_active[w, k, h] != 0:
            b = w * n_segments + act_index[w, k, h]
            grasp_body[w, h] = b
            body_flags[b] = BODY_KINEMATIC
            x = body_q[b]
            grasp_p0[w, h] = wp.transform_get_translation(x)
            grasp_q0[w, h] = wp.transform_get_rotation(x)
            grasp_delta[w, h] = act_delta[w, k, h]
    phase[w] = MANIP
    frame[w] = 0


@wp.kernel
def snap_and_record(
    body_q: wp.array(dtype=wp.transform),
    n_segments: int,
    snap: wp.array(dtype=wp.int32),
    record_slot: wp.array(dtype=wp.int32),
    ref_pos: wp.array(dtype=wp.vec3),
    rec_pos: wp.array3d(dtype=wp.vec3),
):
    """Start a new settle window and/or store the rested state, as `advance_phase` decided."""
    b = wp.tid()
    w = b // n_segments
    p = wp.transform_get_translation(body_q[b])
    if snap[w] != 0:
        ref_pos[b] = p
    slot = record_slot[w]
    if slot >= 0:
        rec_pos[w, slot, b - w * n_segments] = p


@wp.kernel
def load_worlds(
    worlds: wp.array(dtype=wp.int32),
    poses: wp.array2d(dtype=wp.transform),
    active: wp.array3d(dtype=wp.int32),
    index: wp.array3d(dtype=wp.int32),
    delta: wp.array3d(dtype=wp.vec2),
    n_segments: int,
    n_transitions: int,
    body_q0: wp.array(dtype=wp.transform),
    body_q1: wp.array(dtype=wp.transform),
    body_qd0: wp.array(dtype=wp.spatial_vector),
    body_qd1: wp.array(dtype=wp.spatial_vector),
    body_flags: wp.array(dtype=wp.int32),
    ref_pos: wp.array(dtype=wp.vec3),
    last_pos: wp.array(dtype=wp.vec3),
    act_active: wp.array3d(dtype=wp.int32),
    act_index: wp.array3d(dtype=wp.int32),
    act_delta: wp.array3d(dtype=wp.vec2),
):
    """Place a fresh episode's rope in its world and copy its actions (one thread per segment)."""
    j, i = wp.tid()
    w = worlds[j]
    b = w * n_segments + i
    x = poses[j, i]
    body_q0[b] = x
    body_q1[b] = x
    body_qd0[b] = wp.spatial_vector()
    body_qd1[b] = wp.spatial_vector()
    body_flags[b] = BODY_DYNAMIC
    p = wp.transform_get_translation(x)
    ref_pos[b] = p
    last_pos[b] = p
    for t in range(i, n_transitions, n_segments):
        for h in range(2):
            act_active[w, t, h] = active[j, t, h]
            act_index[w, t, h] = index[j, t, h]
            act_delta[w, t, h] = delta[j, t, h]


@wp.kernel
def start_worlds(
    worlds: wp.array(dtype=wp.int32),
    new_phase: int,
    phase: wp.array(dtype=wp.int32),
    frame: wp.array(dtype=wp.int32),
    clock: wp.array(dtype=wp.int32),
    step: wp.array(dtype=wp.int32),
    quiet: wp.array(dtype=wp.int32),
    motion: wp.array(dtype=wp.float32),
    fault: wp.array(dtype=wp.int32),
    grasp_body: wp.array2d(dtype=wp.int32),
    world_mask: wp.array(dtype=wp.bool),
):
    """Reset the per-world counters of freshly loaded (or parked) worlds."""
    j = wp.tid()
    w = worlds[j]
    phase[w] = new_phase
    frame[w] = 0
    clock[w] = 0
    step[w] = 0
    quiet[w] = 0
    motion[w] = 0.0
    fault[w] = 0
    grasp_body[w, 0] = -1
    grasp_body[w, 1] = -1
    world_mask[w] = True
