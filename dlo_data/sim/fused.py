"""A fused rigid-VBD iteration path for rope worlds: one block per world, one launch per substep.

Newton 1.8's `SolverVBD` runs each of a substep's 10 iterations as separate launches over all
W x 70 bodies: per colour a contact accumulation and a body solve, then the contact and joint dual
updates, 60 launches a substep, each streaming every world's bodies, joints and contact slots
through the GPU's memory once. A rope world is tiny (70 bodies, 70 joints, ~200 contacts) and
never interacts with another world, so this path gives each world one thread block that runs all
iterations of a substep itself, with block barriers where Newton has launch boundaries. A world's
data stays in the SM's cache for the whole substep and the substep costs one launch.

The equations are Newton's own: every force, Hessian, 6x6 solve and dual step calls the `@wp.func`
that Newton's kernels call (`evaluate_rigid_contact_from_collision`, `evaluate_joint_force_hessian`,
`ldlt6_solve`, `_compliant_contact_dual_step`, `_update_joint_structural_dual`, ...). What this
module writes itself is only the schedule, in the order Newton's launches give:

    per iteration:  zero each body's force/Hessian accumulators
                    per colour (even, odd segments): accumulate contacts | barrier | solve | barrier
                    contact duals (each contact by its first dynamic body) and rod-joint duals
                    barrier

Newton's per-substep prologue and epilogue (inertial prediction, contact lists, warm start,
velocity update) still run as Newton launches. On CPU the result is Newton's bit for bit
(contact partial sums are added in Newton's CPU thread order; tests/test_sim_fused.py). On CUDA
it may differ by rounding: Newton sums contact terms with atomics in no guaranteed order and
compiles its solve with fast-math; this path has no atomics, so a seed gives the same episode on
every run of one device. The path covers exactly what a rope world uses (ROD and FREE joints,
rigid contacts, compliant ALM) and refuses any other model at build time rather than simulating
it differently.
"""

from __future__ import annotations

from typing import Any

import warp as wp
from newton._src.sim import JointType
from newton._src.sim.contacts import contact_surface_separation
from newton._src.solvers.vbd import rigid_vbd_kernels as rk
from newton._src.solvers.vbd.solver_vbd import SolverVBD

NUM_CONTACT_PARTS = 4  # Newton's _NUM_CONTACT_THREADS_PER_BODY: partial sums per body, in order
COLORS = 2  # world.py colours a chain's bodies even / odd


@wp.func_native("WP_TILE_SYNC();")
def block_sync(): ...


@wp.func
def accumulate_contacts(
    body_id: int, dt: float, body_q_prev: wp.array[wp.transform], body_q: wp.array[wp.transform],
    body_com: wp.array[wp.vec3], body_inv_mass: wp.array[float], friction_epsilon: float,
    contact_penalty_k: wp.array[float], contact_normal_rho: wp.array[float],
    contact_material_ke: wp.array[float], contact_material_kd: wp.array[float],
    contact_material_mu: wp.array[float], contact_tangent_rho: wp.array[float],
    contact_lambda: wp.array[wp.vec3], contact_C0: wp.array[wp.vec3], stab_alpha: float,
    legacy_hard: int, compliant_alm: int, rigid_contact_count: wp.array[int],
    shape0: wp.array[int], shape1: wp.array[int], point0: wp.array[wp.vec3],
    point1: wp.array[wp.vec3], surface_velocity: wp.array[wp.vec3], offset0: wp.array[wp.vec3],
    offset1: wp.array[wp.vec3], normal: wp.array[wp.vec3], margin0: wp.array[float],
    margin1: wp.array[float], shape_body: wp.array[wp.int32], buffer_size: int,
    contact_counts: wp.array[wp.int32], contact_indices: wp.array[wp.int32],
    body_forces: wp.array[wp.vec3], body_torques: wp.array[wp.vec3],
    h_ll_out: wp.array[wp.mat33], h_al_out: wp.array[wp.mat33], h_aa_out: wp.array[wp.mat33],
    parts: int,
):
    """One body's rigid-contact force and Hessian, summed as Newton's per-body kernel sums it.

    `parts` is NUM_CONTACT_PARTS passed as a runtime value: a constant bound would make Warp
    unroll the loop (it unrolls fixed ranges up to 16) and inline the contact evaluation four
    times, which with the colour loop gave a 1.1 MB kernel that thrashed the instruction cache
    (docs/generate.md; `benchmarks/kernel_resources.py` reads the compiled sizes).
    """
    if body_inv_mass[body_id] <= 0.0:
        return
    num = wp.min(contact_counts[body_id], buffer_size)
    count = rigid_contact_count[0]
    for part in range(parts):
        f_acc = wp.vec3(0.0)
        t_acc = wp.vec3(0.0)
        ll = wp.mat33(0.0)
        al = wp.mat33(0.0)
        aa = wp.mat33(0.0)
        i = part
        while i < num:
            c = contact_indices[body_id * buffer_size + i]
            i += parts
            if c >= count:
                continue
            s0 = shape0[c]
            s1 = shape1[c]
            b0 = -1
            b1 = -1
            if s0 >= 0:
                b0 = shape_body[s0]
            if s1 >= 0:
                b1 = shape_body[s1]
            if b0 != body_id and b1 != body_id:
                continue
            cp0 = point0[c]
            cp1 = point1[c]
            n = normal[c]
            p0 = cp0
            p1 = cp1
            if b0 >= 0:
                p0 = wp.transform_point(body_q[b0], cp0)
            if b1 >= 0:
                p1 = wp.transform_point(body_q[b1], cp1)
            c_n = -contact_surface_separation(p0, p1, n, margin0[c], margin1[c])
            lam_n = 0.0
            c_eff = c_n
            lam = wp.vec3(0.0)
            weight = rk._load_solve_weight(contact_penalty_k, contact_normal_rho, c, compliant_alm)
            material_k = contact_material_ke[c]
            friction_c0 = wp.vec3(0.0)
            if legacy_hard == 1 or compliant_alm == 1:
                lam = contact_lambda[c]
                lam_n = wp.dot(lam, n)
                c0 = contact_C0[c]
                c0_n = wp.dot(n, c0)
                c_eff = c_n - stab_alpha * c0_n
                friction_c0 = (1.0 - stab_alpha) * (c0 - n * c0_n)
            if c_n <= rk._SMALL_LENGTH_EPS and lam_n <= 0.0:
                continue
            primal_k, lam_n_eff = rk._material_force_terms(weight, material_k, lam_n, compliant_alm)
            if primal_k * c_eff + lam_n_eff <= 0.0 and lam_n <= 0.0:
                continue
            v_surface = wp.vec3(0.0)
            if surface_velocity:
                v_surface = surface_velocity[c]
            f0, t0, ll0, al0, aa0, f1, t1, ll1, al1, aa1 = rk.evaluate_rigid_contact_from_collision(
                b0, b1, body_q, body_q_prev, body_com, cp0, cp1, v_surface, offset0[c], offset1[c],
                n, c_eff, weight, material_k, contact_tangent_rho[c], contact_material_kd[c], lam,
                contact_material_mu[c], friction_epsilon, legacy_hard, compliant_alm, dt,
                friction_c0,
            )
            if body_id == b0:
                f_acc += f0
                t_acc += t0
                ll += ll0
                al += al0
                aa += aa0
            else:
                f_acc += f1
                t_acc += t1
                ll += ll1
                al += al1
                aa += aa1
        body_forces[body_id] = body_forces[body_id] + f_acc
        body_torques[body_id] = body_torques[body_id] + t_acc
        h_ll_out[body_id] = h_ll_out[body_id] + ll
        h_al_out[body_id] = h_al_out[body_id] + al
        h_aa_out[body_id] = h_aa_out[body_id] + aa


@wp.func
def contact_dual(
    c: int, body_q: wp.array[wp.transform], body_q_prev: wp.array[wp.transform],
    dt: float, shape0: wp.array[int], shape1: wp.array[int], point0: wp.array[wp.vec3],
    point1: wp.array[wp.vec3], surface_velocity: wp.array[wp.vec3], offset0: wp.array[wp.vec3],
    offset1: wp.array[wp.vec3], normal: wp.array[wp.vec3], margin0: wp.array[float],
    margin1: wp.array[float], shape_body: wp.array[wp.int32], contact_material_mu: wp.array[float],
    contact_C0: wp.array[wp.vec3], stab_alpha: float, legacy_hard: int, compliant_alm: int,
    contact_material_ke: wp.array[float], contact_tangent_rho: wp.array[float],
    contact_normal_rho: wp.array[float], beta: float, contact_penalty_k: wp.array[float],
    contact_lambda: wp.array[wp.vec3],
):
    """One contact's dual (multiplier) and legacy-penalty update, as Newton's per-slot kernel."""
    id0 = shape0[c]
    id1 = shape1[c]
    if id0 < 0 or id1 < 0:
        return
    b0 = shape_body[id0]
    b1 = shape_body[id1]
    if b0 < 0 and b1 < 0:
        return
    cp0 = point0[c]
    cp1 = point1[c]
    a0_local = cp0 + offset0[c]
    a1_local = cp1 + offset1[c]
    p0 = cp0
    a0 = a0_local
    a0_prev = a0_local
    if b0 >= 0:
        p0 = wp.transform_point(body_q[b0], cp0)
        a0 = wp.transform_point(body_q[b0], a0_local)
        a0_prev = wp.transform_point(body_q_prev[b0], a0_local)
    p1 = cp1
    a1 = a1_local
    a1_prev = a1_local
    if b1 >= 0:
        p1 = wp.transform_point(body_q[b1], cp1)
        a1 = wp.transform_point(body_q[b1], a1_local)
        a1_prev = wp.transform_point(body_q_prev[b1], a1_local)
    n = normal[c]
    c_n_raw = -contact_surface_separation(p0, p1, n, margin0[c], margin1[c])
    if legacy_hard == 1 or compliant_alm == 1:
        rho_n = 0.0
        if compliant_alm == 1:
            rho_n = contact_normal_rho[c]
        else:
            rho_n = contact_penalty_k[c]
        material_k = contact_material_ke[c]
        lam = contact_lambda[c]
        mu = contact_material_mu[c]
        c0 = contact_C0[c]
        c0_n = wp.dot(n, c0)
        c_stab_n = c_n_raw - stab_alpha * c0_n
        c0_t = c0 - n * c0_n
        if c_n_raw < 0.0:
            c_stab_n = c_n_raw
        rel = (a0 - a0_prev) - (a1 - a1_prev)
        if surface_velocity:
            rel -= surface_velocity[c] * dt
        tangential = rel - n * wp.dot(n, rel)
        residual = tangential + (1.0 - stab_alpha) * c0_t
        if compliant_alm == 1:
            contact_lambda[c] = rk._compliant_contact_dual_step(
                lam, n, c_stab_n, residual, material_k, mu, rho_n, contact_tangent_rho[c]
            )
        else:
            lam_n_old = wp.dot(lam, n)
            lam_t_old = lam - n * lam_n_old
            lam_n_new = wp.max(lam_n_old + rho_n * c_stab_n, 0.0)
            lam_t_new = lam_t_old + rho_n * residual
            lam_t_new = rk._project_coulomb_tangent(lam_t_new, wp.length(lam_t_new), mu * lam_n_new)
            contact_lambda[c] = n * lam_n_new + lam_t_new
    if compliant_alm == 0 and c_n_raw > 0.0:
        contact_penalty_k[c] = rk._ramp_penalty_k(
            contact_penalty_k[c], contact_material_ke[c], beta, c_n_raw
        )


@wp.func
def rod_joint_dual(
    j: int, joint_type: wp.array[int], joint_enabled: wp.array[bool],
    joint_parent: wp.array[int], joint_child: wp.array[int],
    joint_X_p: wp.array[wp.transform], joint_X_c: wp.array[wp.transform],
    rest_kb: wp.array[wp.vec3], rest_twist: wp.array[float],
    constraint_start: wp.array[int], body_q: wp.array[wp.transform],
    joint_C0_lin: wp.array[wp.vec3], joint_C0_ang: wp.array[wp.vec3],
    joint_is_hard: wp.array[wp.int32], stab_alpha: float, joint_material_k: wp.array[float],
    joint_rho: wp.array[float], compliant_alm: int, beta_lin: float, beta_ang: float,
    joint_penalty_k: wp.array[float], joint_lambda_lin: wp.array[wp.vec3],
    joint_lambda_ang: wp.array[wp.vec3],
):
    """A ROD joint's structural duals (stretch, shear, bend, twist), as Newton's joint kernel."""
    if not joint_enabled[j]:
        return
    if joint_type[j] != JointType.ROD:
        return  # the rope's root FREE joint has no duals
    parent = joint_parent[j]
    child = joint_child[j]
    if child < 0:
        return
    x_wp = joint_X_p[j]
    if parent >= 0:
        x_wp = body_q[parent] * joint_X_p[j]
    x_wc = body_q[child] * joint_X_c[j]
    q_wp = wp.transform_get_rotation(x_wp)
    q_wc = wp.transform_get_rotation(x_wc)
    c_vec = wp.transform_get_translation(x_wc) - wp.transform_get_translation(x_wp)
    kappa = rk.compute_geometric_rod_kappa_cached_z(q_wp, q_wc, rest_kb[j], rest_twist[j])
    s = constraint_start[j]
    u = wp.quat_rotate_inv(q_wp, c_vec)
    lam_lin = joint_lambda_lin[j]
    c0_lin = joint_C0_lin[j]
    lam_stretch = rk._update_joint_structural_dual(
        wp.vec3(0.0, 0.0, u[2]), wp.vec3(0.0, 0.0, c0_lin[2]), stab_alpha, joint_penalty_k,
        joint_rho, joint_material_k, joint_is_hard, s, wp.vec3(0.0, 0.0, lam_lin[2]),
        compliant_alm, beta_lin,
    )
    if compliant_alm == 0 and joint_is_hard[s] == 0:
        lam_stretch = wp.vec3(0.0)
    lam_shear = rk._update_joint_structural_dual(
        wp.vec3(u[0], u[1], 0.0), wp.vec3(c0_lin[0], c0_lin[1], 0.0), stab_alpha,
        joint_penalty_k, joint_rho, joint_material_k, joint_is_hard, s + 1,
        wp.vec3(lam_lin[0], lam_lin[1], 0.0), compliant_alm, beta_lin,
    )
    if compliant_alm == 0 and joint_is_hard[s + 1] == 0:
        lam_shear = wp.vec3(0.0)
    joint_lambda_lin[j] = lam_stretch + lam_shear
    lam_ang = joint_lambda_ang[j]
    c0_ang = joint_C0_ang[j]
    lam_bend = rk._update_joint_structural_dual(
        wp.vec3(kappa[0], kappa[1], 0.0), wp.vec3(c0_ang[0], c0_ang[1], 0.0), stab_alpha,
        joint_penalty_k, joint_rho, joint_material_k, joint_is_hard, s + 2,
        wp.vec3(lam_ang[0], lam_ang[1], 0.0), compliant_alm, beta_ang,
    )
    if compliant_alm == 0 and joint_is_hard[s + 2] == 0:
        lam_bend = wp.vec3(0.0)
    lam_twist = rk._update_joint_structural_dual(
        wp.vec3(0.0, 0.0, kappa[2]), wp.vec3(0.0, 0.0, c0_ang[2]), stab_alpha, joint_penalty_k,
        joint_rho, joint_material_k, joint_is_hard, s + 3, wp.vec3(0.0, 0.0, lam_ang[2]),
        compliant_alm, beta_ang,
    )
    if compliant_alm == 0 and joint_is_hard[s + 3] == 0:
        lam_twist = wp.vec3(0.0)
    joint_lambda_ang[j] = lam_bend + lam_twist


@wp.struct
class Joints:
    """The joint arrays Newton's joint force and dual kernels read (model + solver state)."""

    type: wp.array[int]
    enabled: wp.array[bool]
    parent: wp.array[int]
    child: wp.array[int]
    X_p: wp.array[wp.transform]
    X_c: wp.array[wp.transform]
    axis: wp.array[wp.vec3]
    rest_kb: wp.array[wp.vec3]
    rest_twist: wp.array[float]
    qd_start: wp.array[int]
    target_q_start: wp.array[int]
    constraint_start: wp.array[int]
    penalty_k: wp.array[float]
    rho: wp.array[float]
    material_k: wp.array[float]
    penalty_kd: wp.array[float]
    sigma_start: wp.array[wp.vec3]
    C_fric: wp.array[wp.vec3]
    target_ke: wp.array[float]
    target_kd: wp.array[float]
    target_q: wp.array[float]
    target_qd: wp.array[float]
    limit_lower: wp.array[float]
    limit_upper: wp.array[float]
    limit_ke: wp.array[float]
    limit_kd: wp.array[float]
    drive_limit_support: wp.array[float]
    drive_lambda: wp.array[float]
    limit_lambda: wp.array[float]
    lambda_lin: wp.array[wp.vec3]
    lambda_ang: wp.array[wp.vec3]
    C0_lin: wp.array[wp.vec3]
    C0_ang: wp.array[wp.vec3]
    is_hard: wp.array[wp.int32]
    dof_dim: wp.array2d[int]
    rest_angle: wp.array[float]
    angle_prev: wp.array[float]
    alpha: float
    beta_lin: float
    beta_ang: float


@wp.struct
class Contacts:
    """Newton's rigid contact slots, the solver's per-contact state and per-body contact lists."""

    count: wp.array[int]
    shape0: wp.array[int]
    shape1: wp.array[int]
    point0: wp.array[wp.vec3]
    point1: wp.array[wp.vec3]
    surface_velocity: wp.array[wp.vec3]
    offset0: wp.array[wp.vec3]
    offset1: wp.array[wp.vec3]
    normal: wp.array[wp.vec3]
    margin0: wp.array[float]
    margin1: wp.array[float]
    penalty_k: wp.array[float]
    normal_rho: wp.array[float]
    material_ke: wp.array[float]
    material_kd: wp.array[float]
    material_mu: wp.array[float]
    tangent_rho: wp.array[float]
    lam: wp.array[wp.vec3]
    C0: wp.array[wp.vec3]
    alpha: float
    beta: float
    legacy_hard: int
    buffer_size: int
    body_counts: wp.array[wp.int32]
    body_indices: wp.array[wp.int32]


@wp.struct
class Bodies:
    """Body state and the per-body force/Hessian accumulators."""

    q: wp.array[wp.transform]
    q_prev: wp.array[wp.transform]
    q_rest: wp.array[wp.transform]
    mass: wp.array[float]
    inv_mass: wp.array[float]
    inertia: wp.array[wp.mat33]
    inertia_q: wp.array[wp.transform]
    com: wp.array[wp.vec3]
    shape_body: wp.array[wp.int32]
    forces: wp.array[wp.vec3]
    torques: wp.array[wp.vec3]
    h_ll: wp.array[wp.mat33]
    h_al: wp.array[wp.mat33]
    h_aa: wp.array[wp.mat33]


@wp.func
def solve_body(b: int, dt: float, bd: Bodies, jt: Joints,
               adjacency: rk.RigidForceElementAdjacencyInfo, compliant_alm: int):
    """One body's AVBD update: inertia + contacts + joints into a 6x6 system, solved by LDL^T."""
    q_cur = bd.q[b]
    if bd.inv_mass[b] == 0.0:
        return  # kinematic (grasped) body: Newton writes its pose back unchanged
    inv_dt2 = 1.0 / (dt * dt)
    q_star = bd.inertia_q[b]
    com_local = bd.com[b]
    m = bd.mass[b]
    inertia = bd.inertia[b]
    rot_cur = wp.transform_get_rotation(q_cur)
    rot_star = wp.transform_get_rotation(q_star)
    com_cur = wp.transform_get_translation(q_cur) + wp.quat_rotate(rot_cur, com_local)
    com_star = wp.transform_get_translation(q_star) + wp.quat_rotate(rot_star, com_local)
    coeff = m * inv_dt2
    f_lin = (com_star - com_cur) * coeff
    dq = wp.mul(wp.quat_inverse(rot_cur), rot_star)
    if dq[3] < 0.0:
        dq = wp.quat(-dq[0], -dq[1], -dq[2], -dq[3])
    axis, angle = wp.quat_to_axis_angle(dq)
    tau = wp.quat_rotate(rot_cur, inertia * (axis * angle * inv_dt2))
    r = wp.quat_to_matrix(rot_cur)
    f_torque = tau + bd.torques[b]
    f_force = f_lin + bd.forces[b]
    h_aa = inv_dt2 * (r * inertia * wp.transpose(r)) + bd.h_aa[b]
    h_al = bd.h_al[b]
    h_ll = bd.h_ll[b] + wp.diag(wp.vec3(coeff))
    for k in range(rk.get_body_num_adjacent_joints(adjacency, b)):
        j = rk.get_body_adjacent_joint_id(adjacency, b, k)
        jf, jtq, jll, jal, jaa = rk.evaluate_joint_force_hessian(
            b, j, bd.q, bd.q_prev, bd.q_rest, bd.com, jt.type, jt.enabled, jt.parent, jt.child,
            jt.X_p, jt.X_c, jt.axis, jt.rest_kb, jt.rest_twist, jt.qd_start, jt.target_q_start,
            jt.constraint_start, jt.penalty_k, jt.rho, jt.material_k, jt.penalty_kd,
            jt.sigma_start, jt.C_fric, jt.target_ke, jt.target_kd, jt.target_q, jt.target_qd,
            jt.limit_lower, jt.limit_upper, jt.limit_ke, jt.limit_kd, jt.drive_limit_support,
            jt.drive_lambda, jt.limit_lambda, jt.lambda_lin, jt.lambda_ang, jt.C0_lin, jt.C0_ang,
            jt.is_hard, jt.alpha, compliant_alm, jt.dof_dim, jt.rest_angle, jt.angle_prev, dt,
        )
        f_force = f_force + jf
        f_torque = f_torque + jtq
        h_ll = h_ll + jll
        h_al = h_al + jal
        h_aa = h_aa + jaa
    eps = 1.0e-9 * (wp.trace(h_aa) / 3.0 + 1.0)
    h_aa = h_aa + wp.diag(wp.vec3(eps))
    x_inc, w_world = rk.ldlt6_solve(h_ll, h_aa, h_al, f_force, f_torque)
    half = w_world * 0.5  # Newton 1.8 takes the small-angle quaternion (_USE_SMALL_ANGLE_APPROX)
    dq_world = wp.normalize(wp.quat(half[0], half[1], half[2], 1.0))
    rot_new = wp.normalize(wp.mul(dq_world, rot_cur))
    com_new = com_cur + x_inc
    bd.q[b] = wp.transform(com_new - wp.quat_rotate(rot_new, com_local), rot_new)


@wp.kernel(enable_backward=False)
def fused_iterations(
    iterations: int,
    bodies_per_world: int,
    joints_per_world: int,
    dt: float,
    friction_epsilon: float,
    compliant_alm: int,
    bd: Bodies,
    jt: Joints,
    ct: Contacts,
    adjacency: rk.RigidForceElementAdjacencyInfo,
    colors: int,
    contact_parts: int,
):
    """All rigid VBD iterations of one substep for one world (one block; lanes stride bodies).

    `colors` (2) and `contact_parts` (NUM_CONTACT_PARTS) are runtime values so that Warp keeps
    their loops as loops instead of unrolling them (see `accumulate_contacts`).
    """
    w, lane = wp.tid()
    lanes = wp.block_dim()
    first = w * bodies_per_world
    for _it in range(iterations):
        i = lane
        while i < bodies_per_world:
            b = first + i
            bd.forces[b] = wp.vec3(0.0)
            bd.torques[b] = wp.vec3(0.0)
            bd.h_ll[b] = wp.mat33(0.0)
            bd.h_al[b] = wp.mat33(0.0)
            bd.h_aa[b] = wp.mat33(0.0)
            i += lanes
        block_sync()
        for color in range(colors):  # even segments, then odd (world.py's two colours)
            i = color + 2 * lane
            while i < bodies_per_world:
                accumulate_contacts(
                    first + i, dt, bd.q_prev, bd.q, bd.com, bd.inv_mass, friction_epsilon,
                    ct.penalty_k, ct.normal_rho, ct.material_ke, ct.material_kd, ct.material_mu,
                    ct.tangent_rho, ct.lam, ct.C0, ct.alpha, ct.legacy_hard, compliant_alm,
                    ct.count, ct.shape0, ct.shape1, ct.point0, ct.point1, ct.surface_velocity,
                    ct.offset0, ct.offset1, ct.normal, ct.margin0, ct.margin1, bd.shape_body,
                    ct.buffer_size, ct.body_counts, ct.body_indices, bd.forces, bd.torques,
                    bd.h_ll, bd.h_al, bd.h_aa, contact_parts,
                )
                i += 2 * lanes
            block_sync()
            i = color + 2 * lane
            while i < bodies_per_world:
                solve_body(first + i, dt, bd, jt, adjacency, compliant_alm)
                i += 2 * lanes
            block_sync()
        count = ct.count[0]
        i = lane
        while i < bodies_per_world:
            b = first + i
            num = wp.min(ct.body_counts[b], ct.buffer_size)
            for k in range(num):
                c = ct.body_indices[b * ct.buffer_size + k]
                if c < count:
                    s0 = ct.shape0[c]
                    owner = -1
                    if s0 >= 0:
                        owner = bd.shape_body[s0]
                    if owner < 0 or bd.inv_mass[owner] <= 0.0:
                        owner = bd.shape_body[ct.shape1[c]]
                    if owner == b:  # each contact once, by its first dynamic body
                        contact_dual(
                            c, bd.q, bd.q_prev, dt, ct.shape0, ct.shape1, ct.point0, ct.point1,
                            ct.surface_velocity, ct.offset0, ct.offset1, ct.normal, ct.margin0,
                            ct.margin1, bd.shape_body, ct.material_mu, ct.C0, ct.alpha,
                            ct.legacy_hard, compliant_alm, ct.material_ke, ct.tangent_rho,
                            ct.normal_rho, ct.beta, ct.penalty_k, ct.lam,
                        )
            i += lanes
        j = lane
        while j < joints_per_world:
            rod_joint_dual(
                w * joints_per_world + j, jt.type, jt.enabled, jt.parent, jt.child, jt.X_p,
                jt.X_c, jt.rest_kb, jt.rest_twist, jt.constraint_start, bd.q, jt.C0_lin,
                jt.C0_ang, jt.is_hard, jt.alpha, jt.material_k, jt.rho, compliant_alm,
                jt.beta_lin, jt.beta_ang, jt.penalty_k, jt.lambda_lin, jt.lambda_ang,
            )
            j += lanes
        block_sync()


@wp.kernel(enable_backward=False)
def kinematic_contact_duals(
    iterations: int, dt: float, compliant_alm: int, bd: Bodies, ct: Contacts,
):
    """Duals of contacts with no dynamic body (a grasped segment on the table).

    Newton updates every contact slot each iteration; such a contact is in no body's list and
    touches no dynamic body, so nothing in the iterations reads it and its poses are fixed during
    the substep: its `iterations` updates in a row give Newton's values (they matter as the warm
    start once the segment is released).
    """
    c = wp.tid()
    if c >= ct.count[0]:
        return
    s0 = ct.shape0[c]
    s1 = ct.shape1[c]
    if s0 < 0 or s1 < 0:
        return
    b0 = bd.shape_body[s0]
    b1 = bd.shape_body[s1]
    if b0 >= 0 and bd.inv_mass[b0] > 0.0:
        return
    if b1 >= 0 and bd.inv_mass[b1] > 0.0:
        return
    for _it in range(iterations):
        contact_dual(
            c, bd.q, bd.q_prev, dt, ct.shape0, ct.shape1, ct.point0, ct.point1,
            ct.surface_velocity, ct.offset0, ct.offset1, ct.normal, ct.margin0, ct.margin1,
            bd.shape_body, ct.material_mu, ct.C0, ct.alpha, ct.legacy_hard, compliant_alm,
            ct.material_ke, ct.tangent_rho, ct.normal_rho, ct.beta, ct.penalty_k, ct.lam,
        )


def _supported(solver: SolverVBD, model: Any, bodies_per_world: int) -> str | None:
    """Why the fused path cannot run this model (None when it can)."""
    import numpy as np

    if model.particle_count or model.tendon_count or model.attachment_particle_body_count:
        return "the model has particles, tendons or attachments"
    if solver.rigid_soft_enable_dat or solver._has_joint_mimics:
        return "penetration-free truncation or joint mimics are on"
    if solver.integrate_with_external_rigid_solver or not solver._integrates_rigid_bodies:
        return "the solver does not integrate the rigid bodies itself"
    if solver.collision_pipeline is not None:
        return "the solver runs collision detection inside its iterations"
    if model.body_count % bodies_per_world or model.joint_count % model.world_count:
        return "worlds are not laid out as equal contiguous blocks"
    types = set(np.unique(model.joint_type.numpy()).tolist())
    if not types <= {int(JointType.ROD), int(JointType.FREE)}:
        return f"joint types {sorted(types)} (the fused path knows ROD and FREE)"
    idx = np.arange(model.body_count)
    colors = [np.asarray(g.numpy()) for g in model.body_color_groups]
    if len(colors) != 2 or any(
        not np.array_equal(np.sort(g), idx[idx % bodies_per_world % 2 == k])
        for k, g in enumerate(colors)
    ):
        return "bodies are not coloured even/odd per rope"
    return None


class FusedCableVBD(SolverVBD):
    """Newton's SolverVBD with the iteration loop replaced by one world-per-block launch.

    `lanes` threads work on each world (1 on CPU, where Warp runs a block's threads as fibers;
    32 on CUDA). The prologue and epilogue of each substep are Newton's unchanged.
    """

    def __init__(self, model: Any, *, bodies_per_world: int, lanes: int, **kwargs: Any):
        super().__init__(model, **kwargs)
        why = _supported(self, model, bodies_per_world)
        if why:
            raise ValueError(f"the fused VBD path cannot run this model: {why}")
        self.bodies_per_world = bodies_per_world
        self.lanes = lanes
        self.n_worlds = model.body_count // bodies_per_world
        self.joints_per_world = model.joint_count // self.n_worlds
        self._fused_pending = False

    def step(self, state_in, state_out, control, contacts, dt, **kwargs: Any) -> None:
        self._fused_pending = True
        super().step(state_in, state_out, control, contacts, dt, **kwargs)

    def _solve_rigid_body_iteration(self, state_in, state_out, control, contacts, dt) -> None:
        """Newton calls this once per iteration; the first call runs all of them."""
        if not self._fused_pending:
            return
        self._fused_pending = False
        bd, jt, ct = self._structs(state_in, control, contacts)
        alm = int(self.rigid_compliant_alm)
        wp.launch_tiled(
            fused_iterations, dim=[self.n_worlds],
            inputs=[self.iterations, self.bodies_per_world, self.joints_per_world, float(dt),
                    float(self.friction_epsilon), alm, bd, jt, ct, self.rigid_adjacency,
                    COLORS, NUM_CONTACT_PARTS],
            block_dim=self.lanes, device=self.device,
        )
        if contacts is not None and contacts.rigid_contact_max > 0:
            wp.launch(kinematic_contact_duals, dim=contacts.rigid_contact_max,
                      inputs=[self.iterations, float(dt), alm, bd, ct], device=self.device)

    def _structs(self, state_in, control, contacts) -> tuple[Bodies, Joints, Contacts]:
        """The arrays of this substep (state_in ping-pongs between two states)."""
        if contacts is None:
            raise ValueError("the fused VBD path needs the collision pipeline's contacts")
        m, c = self.model, contacts
        bd = _filled(
            Bodies(), q=state_in.body_q, q_prev=self.body_q_prev, q_rest=m.body_q,
            mass=m.body_mass, inv_mass=self.body_inv_mass_effective, inertia=m.body_inertia,
            inertia_q=self.body_inertia_q, com=m.body_com, shape_body=m.shape_body,
            forces=self.body_forces, torques=self.body_torques, h_ll=self.body_hessian_ll,
            h_al=self.body_hessian_al, h_aa=self.body_hessian_aa,
        )
        jt = _filled(
            Joints(), type=m.joint_type, enabled=m.joint_enabled, parent=m.joint_parent,
            child=m.joint_child, X_p=m.joint_X_p, X_c=m.joint_X_c, axis=m.joint_axis,
            rest_kb=self.joint_rod_rest_kb_local, rest_twist=self.joint_rod_rest_twist,
            qd_start=m.joint_qd_start, target_q_start=m.joint_target_q_start,
            constraint_start=self.joint_constraint_start, penalty_k=self.joint_penalty_k,
            rho=self.joint_rho, material_k=self.joint_material_k,
            penalty_kd=self.joint_penalty_kd, sigma_start=self.joint_sigma_start,
            C_fric=self.joint_C_fric, target_ke=m.joint_target_ke, target_kd=m.joint_target_kd,
            target_q=control.joint_target_q, target_qd=control.joint_target_qd,
            limit_lower=m.joint_limit_lower, limit_upper=m.joint_limit_upper,
            limit_ke=m.joint_limit_ke, limit_kd=m.joint_limit_kd,
            drive_limit_support=self.joint_drive_limit_support,
            drive_lambda=self.joint_drive_lambda, limit_lambda=self.joint_limit_lambda,
            lambda_lin=self.joint_lambda_lin, lambda_ang=self.joint_lambda_ang,
            C0_lin=self.joint_C0_lin, C0_ang=self.joint_C0_ang, is_hard=self.joint_is_hard,
            dof_dim=m.joint_dof_dim, rest_angle=self.joint_rest_angle,
            angle_prev=self.joint_angle_prev, alpha=float(self.rigid_joint_alpha),
            beta_lin=float(self.rigid_linear_beta), beta_ang=float(self.rigid_angular_beta),
        )
        ct = _filled(
            Contacts(), count=c.rigid_contact_count, shape0=c.rigid_contact_shape0,
            shape1=c.rigid_contact_shape1, point0=c.rigid_contact_point0,
            point1=c.rigid_contact_point1, surface_velocity=c.rigid_contact_surface_velocity,
            offset0=c.rigid_contact_offset0, offset1=c.rigid_contact_offset1,
            normal=c.rigid_contact_normal, margin0=c.rigid_contact_margin0,
            margin1=c.rigid_contact_margin1, penalty_k=self.body_body_contact_penalty_k,
            normal_rho=self.body_body_contact_normal_rho,
            material_ke=self.body_body_contact_material_ke,
            material_kd=self.body_body_contact_material_kd,
            material_mu=self.body_body_contact_material_mu,
            tangent_rho=self.body_body_contact_tangent_rho, lam=self.body_body_contact_lambda,
            C0=self.body_body_contact_C0, alpha=float(self.rigid_contact_alpha),
            beta=float(self.rigid_linear_beta), legacy_hard=int(self.rigid_contact_hard),
            buffer_size=int(self.body_body_contact_buffer_pre_alloc),
            body_counts=self.body_body_contact_counts,
            body_indices=self.body_body_contact_indices,
        )
        return bd, jt, ct


def _filled(struct: Any, **fields: Any) -> Any:
    """A Warp struct with the given fields set (the names are the struct's own)."""
    for name, value in fields.items():
        setattr(struct, name, value)
    return struct
