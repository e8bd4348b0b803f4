"""Build one Newton model holding W independent ropes (one world each) on a shared ground plane.

Findings behind the choices (docs/findings.md, 'Many worlds' and 'Rod collisions'): `replicate`
is ~30x faster than an `add_world` loop, capsules i and i+2 touch when straight (2 r = segment
length) and must not collide, and a chain needs only two colours (even / odd segments), which we
set directly instead of running the builder's graph colouring over W x 70 bodies.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from dlo_data.sim.recipe import Recipe


@dataclass
class World:
    """The finalized model, its solver, collision pipeline and two ping-pong states."""

    model: Any
    solver: Any
    pipeline: Any
    contacts: Any
    state_0: Any
    state_1: Any
    control: Any
    n_worlds: int
    n_segments: int
    build_seconds: float


def fused_lanes(device: str) -> int:
    """Threads per world on the fused path: two warps on CUDA, one on CPU (a block's threads are
    fibers there). 64 lanes cover a colour's 35 bodies in one pass where 32 need two: 13.52 against
    17.39 ms per substep at W = 2048 on an H100 (docs/generate.md). `DLO_DATA_FUSED_LANES`
    overrides it (benchmarks; tests of the barriers)."""
    env = os.environ.get("DLO_DATA_FUSED_LANES")
    if env:
        return int(env)
    return 64 if device.startswith("cuda") else 1


def straight_nodes(recipe: Recipe) -> np.ndarray:
    """A straight rope on the table along +x, centred at the origin: (N+1, 3)."""
    r = recipe.rope
    x = (np.arange(r.segments + 1) - r.segments / 2) * r.segment_length
    return np.column_stack([x, np.zeros_like(x), np.full_like(x, r.radius)])


def rope_builder(recipe: Recipe) -> Any:
    """One rope as a builder, to be replicated into W worlds."""
    import newton

    r = recipe.rope
    b = newton.ModelBuilder()
    b.rigid_gap = r.contact_gap
    cfg = newton.ModelBuilder.ShapeConfig(
        density=r.density, ke=r.contact_ke, kd=r.contact_kd, mu=r.friction, gap=r.contact_gap
    )
    rod = newton.Rod(straight_nodes(recipe), radius=r.radius, rest_straight=True)
    bodies, _ = b.add_rod(
        rod=rod,
        cfg=cfg,
        stretch_stiffness=r.stretch_stiffness,
        stretch_damping=r.stretch_damping,
        bend_stiffness=r.bend_stiffness_per_joint,
        bend_damping=r.bend_damping,
        label="rope",
    )
    for i in range(len(bodies) - 2):
        for sa in b.body_shapes.get(bodies[i], []):
            for sb in b.body_shapes.get(bodies[i + 2], []):
                b.add_shape_collision_filter_pair(int(sa), int(sb))
    return b


def build_world(recipe: Recipe, n_worlds: int, device: str) -> World:
    """Finalize W ropes plus ground, the VBD solver and a sticky-contact collision pipeline."""
    import newton

    from dlo_data.sim.kernel_tuning import apply_from_env

    apply_from_env()  # DLO_DATA_CUDA_MAX_REGISTERS: per-kernel register caps, before any load
    t0 = time.perf_counter()
    r = recipe.rope
    main = newton.ModelBuilder()
    main.rigid_gap = r.contact_gap
    main.replicate(rope_builder(recipe), copy_count=n_worlds)
    ground = newton.ModelBuilder.ShapeConfig(
        ke=r.contact_ke, kd=r.contact_kd, mu=r.friction, gap=r.contact_gap
    )
    main.add_ground_plane(cfg=ground)
    idx = np.arange(main.body_count)
    seg = idx % r.segments
    main.body_color_groups = [idx[seg % 2 == 0], idx[seg % 2 == 1]]
    model = main.finalize(device=device)
    s = recipe.solver
    pipeline = newton.CollisionPipeline(
        model,
        broad_phase=s.broad_phase,
        contact_matching=s.contact_matching,
        rigid_contact_max=s.contacts_per_world * n_worlds,
    )
    options = dict(
        iterations=recipe.solver.iterations,
        rigid_contact_history=s.contact_matching != "disabled",
        rigid_body_contact_buffer_size=64,
    )
    if s.path == "fused":
        from dlo_data.sim.fused import FusedCableVBD

        lanes = fused_lanes(str(device))
        solver = FusedCableVBD(model, bodies_per_world=r.segments, lanes=lanes, **options)
    else:
        from dlo_data.sim.rod_kernels import apply_from_env as rope_kernels_from_env

        solver = newton.solvers.SolverVBD(model, **options)
        rope_kernels_from_env(solver, model)  # DLO_DATA_ROPE_KERNELS=1: ROD-only kernels
    world = World(
        model=model,
        solver=solver,
        pipeline=pipeline,
        contacts=pipeline.contacts(),
        state_0=model.state(),
        state_1=model.state(),
        control=model.control(),
        n_worlds=n_worlds,
        n_segments=r.segments,
        build_seconds=time.perf_counter() - t0,
    )
    return world
