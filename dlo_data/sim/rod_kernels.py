"""Rope-only versions of Newton's body solve and joint duals, derived at run time from Newton.

Why: on an H100 a Newton-path substep spends 30.2 % in `solve_rigid_body` and 7.8 % in
`update_duals_joint` (docs/generate.md). Both inline the code of every joint type Newton has
(ROD, BALL, FIXED, REVOLUTE, PRISMATIC, D6), although a rope (`newton.Rod` via `add_rod`) has
only ROD joints plus one FREE root joint, which both functions already skip. The generic body
solve compiles for sm_90 to 255 registers, a 64 B stack and 248 KiB of code; keeping only the
ROD branch gives 179 registers, no stack and 68 KiB (`benchmarks/kernel_resources.py --module
rope-solve`). The joint duals go from 178 to 56 registers.

How, without copying Newton's code into this repository: the installed Newton's own source is
read (`inspect.getsource`), edited by a few anchored text edits (each anchor must match exactly
once, or nothing is derived), compiled by Warp as new kernels whose globals are Newton's module
(every helper `@wp.func` is Newton's own object), and swapped into a built `SolverVBD`. The ROD
branch is kept verbatim, and the joint types that are cut return zero / nothing in Newton's code
for a rope anyway, so on CPU the episodes are bit-identical (tests/test_sim_rod_kernels.py).

Opt-in: `DLO_DATA_ROPE_KERNELS=1`. Applied only when the model's joint types are exactly
{ROD, FREE}, it has no tendons and Newton is the version the anchors were written against
(1.8.x); otherwise Newton's own kernels run and one line on stderr says why.
`dlo_data.sim.world.build_world` calls `apply_from_env(solver, model)` after building the solver.

Register caps (`DLO_DATA_CUDA_MAX_REGISTERS`, dlo_data/sim/kernel_tuning.py) set on
`solve_rigid_body` or `update_duals_joint` carry over to the rope-only kernels that replace them.
"""

from __future__ import annotations

import functools
import inspect
import linecache
import os
import re
import sys
import types
from collections.abc import Callable, Mapping
from typing import Any

ENV = "DLO_DATA_ROPE_KERNELS"

#: The Newton release the anchors below were written against (any 1.8.x patch release).
NEWTON_SERIES = "1.8."

_NAMESPACE = "dlo_data.sim._rope_kernels_derived"

#: The type gate both Newton functions start with: "not one of the six joint types -> skip".
_GATE = re.compile(
    r"    if \(\n        jt != JointType\.ROD\n(?:        and jt != JointType\.\w+\n)+    \):\n"
)
_ROD_RETURN = (
    "        return total_force, total_torque, total_H_ll, total_H_al, total_H_aa\n"
    "\n    P_I = wp.identity(3, float)\n"
)
_DUALS_ROD_END = (
    "        joint_lambda_ang[j] = lam_bend + lam_twist\n        return\n"
    "\n    # BALL joint:"
)


class RopeKernelsUnavailable(Exception):
    """The installed Newton does not fit the derivation (version, an anchor): use Newton's."""


def enabled(environ: Mapping[str, str] | None = None) -> bool:
    """True when `DLO_DATA_ROPE_KERNELS` is 1/true/yes/on."""
    value = (os.environ if environ is None else environ).get(ENV, "")
    return value.strip().lower() in ("1", "true", "yes", "on")


def _replace_once(src: str, old: str | re.Pattern[str], new: str, what: str) -> str:
    """`src` with the one match of `old` replaced by `new`; any other count refuses."""
    if isinstance(old, re.Pattern):
        n = len(old.findall(src))
        if n == 1:
            return old.sub(lambda _m: new, src)
    else:
        n = src.count(old)
        if n == 1:
            return src.replace(old, new)
    raise RopeKernelsUnavailable(f"anchor {what!r} matches {n} times in Newton's source, not once")


def _cut_after(src: str, anchor: str, keep: int, tail: str, what: str) -> str:
    """`src` up to the first `keep` characters of the one match of `anchor`, then `tail`."""
    n = src.count(anchor)
    if n != 1:
        raise RopeKernelsUnavailable(
            f"anchor {what!r} matches {n} times in Newton's source, not once"
        )
    return src[: src.index(anchor) + keep] + tail


def derive_sources(sources: Mapping[str, str]) -> dict[str, str]:
    """Newton's sources {"force_hessian", "solve", "duals"} -> the rope-only sources.

    Pure text: the edits, each anchored to exactly one place. Raises RopeKernelsUnavailable
    naming the first anchor that does not match once.
    """
    gate = "    if jt != JointType.ROD:\n"
    fh = sources["force_hessian"]
    fh = _replace_once(fh, _GATE, gate, "force-hessian type gate")
    keep = _ROD_RETURN.index("\n") + 1
    fh = _cut_after(fh, _ROD_RETURN, keep, "\n    return _zero_force_hessian()\n",
                    "force-hessian end of ROD branch")
    fh = _replace_once(fh, "def evaluate_joint_force_hessian(",
                       "def evaluate_rod_joint_force_hessian(", "force-hessian def")

    solve = sources["solve"]
    solve = _replace_once(solve, "@functools.cache\n", "", "solve factory cache")
    solve = _replace_once(solve, "def create_solve_rigid_body(", "def create_solve_rod_body(",
                          "solve factory def")
    solve = _replace_once(solve, "= evaluate_joint_force_hessian(",
                          "= evaluate_rod_joint_force_hessian(", "solve call of force hessian")
    solve = _replace_once(solve, "    def solve_rigid_body(", "    def solve_rod_body(",
                          "solve kernel def")
    solve = _replace_once(solve, "    return solve_rigid_body\n", "    return solve_rod_body\n",
                          "solve factory return")

    duals = sources["duals"]
    duals = _replace_once(duals, _GATE, gate, "duals type gate")
    keep = _DUALS_ROD_END.index("\n\n") + 1
    duals = _cut_after(duals, _DUALS_ROD_END, keep, "", "duals end of ROD branch")
    duals = _replace_once(duals, "def update_duals_joint(", "def update_duals_rod_joint(",
                          "duals def")
    for name, text in (("force_hessian", fh), ("duals", duals)):
        if "JointType.BALL" in text or "JointType.D6" in text:
            raise RopeKernelsUnavailable(f"the rope-only {name} still names another joint type")
    return {"force_hessian": fh, "solve": solve, "duals": duals}


def newton_sources() -> dict[str, str]:
    """The installed Newton's source of the three functions the derivation edits."""
    from newton._src.solvers.vbd import rigid_vbd_kernels as rk

    return {
        "force_hessian": inspect.getsource(rk.evaluate_joint_force_hessian.func),
        "solve": inspect.getsource(rk.create_solve_rigid_body.__wrapped__),
        "duals": inspect.getsource(rk.update_duals_joint.func),
    }


def _exec_source(src: str, name: str, namespace: dict[str, Any]) -> None:
    """Run `src` in `namespace` under a pseudo file name registered in linecache, so Warp's
    `inspect.getsource` of the new kernels finds their text (nothing is written to disk)."""
    filename = f"<dlo-data rope kernels: {name}>"
    linecache.cache[filename] = (len(src), None, src.splitlines(True), filename)
    exec(compile(src, filename, "exec"), namespace)  # noqa: S102 - Newton's own source, edited


@functools.cache
def rope_kernels(check_version: bool = True) -> tuple[Any, Any]:
    """(rope-only solve kernel without tendons, rope-only joint duals kernel), built once.

    Raises RopeKernelsUnavailable when Newton is not 1.8.x or an anchor does not match.
    """
    import newton
    from newton._src.solvers.vbd import rigid_vbd_kernels as rk

    if check_version and not str(newton.__version__).startswith(NEWTON_SERIES):
        raise RopeKernelsUnavailable(
            f"Newton {newton.__version__} is not the {NEWTON_SERIES}x the anchors were written for"
        )
    src = derive_sources(newton_sources())
    # Newton's module globals (its @wp.func helpers, JointType, wp), under our own module name,
    # so the new functions and kernels land in their own Warp modules, not in Newton's.
    namespace = {k: v for k, v in vars(rk).items() if not k.startswith("__")}
    namespace["__name__"] = _NAMESPACE
    module = types.ModuleType(_NAMESPACE)
    module.__dict__.update(namespace)
    sys.modules[_NAMESPACE] = module  # the derivation in force (a rebuild replaces it)
    namespace = module.__dict__
    try:
        _exec_source(src["force_hessian"], "evaluate_rod_joint_force_hessian", namespace)
        _exec_source(src["solve"], "create_solve_rod_body", namespace)
        _exec_source(src["duals"], "update_duals_rod_joint", namespace)
        return namespace["create_solve_rod_body"](False), namespace["update_duals_rod_joint"]
    except Exception as exc:  # noqa: BLE001 - any failure of the edited source: use Newton's
        raise RopeKernelsUnavailable(
            f"the derived source does not build: {type(exc).__name__}: {exc}"
        ) from exc


def refusal(model: Any) -> str | None:
    """Why the rope-only kernels do not fit this model (None: they do)."""
    import numpy as np
    from newton import JointType

    types_ = {int(t) for t in np.unique(model.joint_type.numpy())} if model.joint_count else set()
    rope = {int(JointType.ROD), int(JointType.FREE)}
    if types_ != rope:
        names = sorted(JointType(t).name for t in types_)
        return f"the model's joint types are {names or 'none'}, not exactly ROD and FREE"
    if getattr(model, "tendon_count", 0):
        return f"the model has {model.tendon_count} tendons"
    return None


def adopt_options(derived: Any, original: Any) -> None:
    """Give a derived kernel the module options the solver set on Newton's (fast_math,
    deterministic; not block_dim, which is the derived module's own) and Newton's kernel's
    register cap, if any."""
    import warp as wp

    opts = dict(original.module.options)
    opts["block_dim"] = derived.module.options.get("block_dim", opts.get("block_dim"))
    if dict(derived.module.options) != opts:
        wp.set_module_options(opts, module=derived.module)
    cap = original.options.get("cuda_max_registers")
    if derived.options.get("cuda_max_registers") != cap:
        if cap is None:
            derived.options.pop("cuda_max_registers", None)
        else:
            derived.options["cuda_max_registers"] = cap
        derived.module.mark_modified()


def install(solver: Any, model: Any, kernels: Callable[[], tuple[Any, Any]] = rope_kernels) -> str:
    """Swap the rope-only kernels into a built `SolverVBD`; returns a one-line note.

    The body solve is a per-solver attribute. The joint duals kernel is a global of Newton's
    `solver_vbd` module that `_solve_rigid_body_iteration` launches; this solver's method is
    wrapped to put the rope kernel there only while it runs (so other solvers in the process,
    and CUDA graphs captured from them, keep Newton's kernel).
    """
    import newton
    import newton._src.solvers.vbd.solver_vbd as sv

    if not isinstance(solver, newton.solvers.SolverVBD):
        return f"rope kernels: not applied ({type(solver).__name__} is not SolverVBD)"
    why = refusal(model)
    if why:
        return f"rope kernels: not applied, Newton's kernels run ({why})"
    try:
        solve, duals = kernels()
    except RopeKernelsUnavailable as exc:
        return f"rope kernels: not applied, Newton's kernels run ({exc})"
    adopt_options(solve, solver._solve_rigid_body_kernel)
    adopt_options(duals, sv.update_duals_joint)
    solver._solve_rigid_body_kernel = solve
    inner = solver._solve_rigid_body_iteration

    def _solve_rigid_body_iteration(*args: Any, **kwargs: Any) -> Any:
        before = sv.update_duals_joint
        sv.update_duals_joint = duals
        try:
            return inner(*args, **kwargs)
        finally:
            sv.update_duals_joint = before

    solver._solve_rigid_body_iteration = _solve_rigid_body_iteration
    solver._dlo_rope_kernels = (solve, duals)
    return "rope kernels: applied (ROD-only body solve and joint duals)"


def apply_from_env(solver: Any, model: Any, environ: Mapping[str, str] | None = None) -> str | None:
    """`install` when `DLO_DATA_ROPE_KERNELS` is on; its note (applied, or why not) goes to
    stderr as one line, so a log says which kernels a run used.

    Returns the note (None when the variable is off: nothing is imported or changed).
    """
    if not enabled(environ):
        return None
    note = install(solver, model)
    print(note, file=sys.stderr, flush=True)
    return note
