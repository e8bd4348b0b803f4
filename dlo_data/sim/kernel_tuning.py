"""Per-kernel CUDA register caps for Newton's rigid VBD kernels, set without copying Newton code.

Why: on an H100 at W = 2048 a Newton-path substep spends 51.5 % in
`accumulate_body_body_contacts_per_body` (235 registers per thread) and 30.2 % in
`solve_rigid_body` (255). At >= 235 registers an SM holds 8 warps (12.5 % occupancy) and both
kernels are latency-bound (docs/generate.md). Warp 1.19 emits `__maxnreg__(N)` for a kernel whose
options carry `cuda_max_registers = N`. The option is part of the kernel's hash. Newton's kernels
are ordinary `wp.Kernel` objects, so this module writes the option into them before their modules
load. It then marks each module modified, so the module hash changes and Warp compiles (and
caches) a separate binary; the uncapped binary stays in the cache beside it.

What it does not change: the arithmetic. A register cap only changes where NVCC keeps values
(registers, or local memory when they spill), not which operations run. On CPU Warp ignores the
option (it only adds a hash salt, so the CPU module recompiles once), and the episodes are
bit-identical (tests/test_sim_kernel_tuning.py). `benchmarks/kernel_resources.py --max-registers`
shows that the CUDA cubin does change: registers, spill (frame) bytes and code size.

    DLO_DATA_CUDA_MAX_REGISTERS="accumulate_body_body_contacts_per_body=128,solve_rigid_body=168"

Empty or unset: nothing changes. `dlo_data.sim.world.build_world` calls `apply_from_env()` once
before the solver is built.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from typing import Any

from dlo_data.errors import DloDataError

ENV = "DLO_DATA_CUDA_MAX_REGISTERS"

#: The kernels that hold ~94 % of a Newton-path substep on an H100 (docs/generate.md).
HOT_KERNELS = (
    "accumulate_body_body_contacts_per_body",
    "solve_rigid_body",
    "update_duals_joint",
    "update_duals_body_body_contacts",
)

#: Caps accepted: a thread can address at most 255 registers; below 16 nearly everything spills.
MIN_REGISTERS, MAX_REGISTERS = 16, 255

# The cap each kernel had before we touched it (None: none), so `reset_register_caps` can undo
# a cap in the same process (tests; benchmarks comparing variants use fresh processes instead).
_ORIGINAL: dict[int, tuple[Any, int | None]] = {}


class KernelTuningError(DloDataError):
    """A register-cap setting names no Newton kernel or a count outside 16..255 (exit 2)."""


def parse_caps(text: str | None, source: str = ENV) -> dict[str, int]:
    """`"name=N,name=N"` -> {name: N}. Empty, unset or `none`: no caps.

    `source` names where the text came from (the variable, a command-line option) in the error.
    """
    caps: dict[str, int] = {}
    if text is None or text.strip().lower() in ("", "none"):
        return caps
    for item in text.split(","):
        item = item.strip()
        if not item:
            continue
        name, sep, value = item.partition("=")
        name, value = name.strip(), value.strip()
        if not sep or not name or not value:
            raise KernelTuningError(f"{source}: {item!r} is not name=N (e.g. solve_rigid_body=168)")
        try:
            n = int(value)
        except ValueError:
            msg = f"{source}: {name}={value!r}: the cap must be an integer"
            raise KernelTuningError(msg) from None
        if not MIN_REGISTERS <= n <= MAX_REGISTERS:
            raise KernelTuningError(
                f"{source}: {name}={n}: the cap must be {MIN_REGISTERS}..{MAX_REGISTERS} registers"
            )
        if name in caps and caps[name] != n:
            raise KernelTuningError(f"{source}: {name} is given twice ({caps[name]} and {n})")
        caps[name] = n
    return caps


def newton_kernels() -> dict[str, list[Any]]:
    """Newton's rigid VBD kernels by their Python function name -> the `wp.Kernel` objects.

    The module-level kernels of `newton._src.solvers.vbd.rigid_vbd_kernels`, plus the ones its
    `functools.cache`d factories build (`create_solve_rigid_body(has_tendons)` for both values:
    the solver picks one by `model.tendon_count`; the cache hands back the very objects the solver
    launches). Several names map to one kernel when Newton aliases it; duplicates are dropped.
    """
    import warp as wp
    from newton._src.solvers.vbd import rigid_vbd_kernels as rk

    found: dict[str, list[Any]] = {}

    def add(kernel: Any) -> None:
        group = found.setdefault(kernel.func.__name__, [])
        if all(k is not kernel for k in group):
            group.append(kernel)

    for obj in list(vars(rk).values()):
        if isinstance(obj, wp.Kernel):
            add(obj)
    add(rk.create_accumulate_body_body_contacts_per_body())
    add(rk.create_compute_rigid_contact_forces())
    add(rk.create_update_duals_body_body_contacts())
    for has_tendons in (False, True):
        add(rk.create_solve_rigid_body(has_tendons))
    return found


def check_names(names: Iterable[str], source: str = ENV) -> dict[str, list[Any]]:
    """Newton's kernels by name (`newton_kernels`), after checking that every name is one."""
    kernels = newton_kernels()
    unknown = sorted(set(names) - set(kernels))
    if unknown:
        hot = [n for n in HOT_KERNELS if n in kernels]
        raise KernelTuningError(
            f"{source}: no Newton rigid VBD kernel named {', '.join(unknown)} (known: "
            f"{', '.join(hot)} and {len(kernels) - len(hot)} more in Newton's rigid_vbd_kernels.py)"
        )
    return kernels


def apply_register_caps(caps: Mapping[str, int], source: str = ENV) -> dict[str, int]:
    """Cap the registers of Newton kernels by name, e.g. {"solve_rigid_body": 168}.

    Call it before the kernels' modules load (a module already loaded is recompiled at its next
    launch, since its hash changes). Returns {kernel key: cap} for what was set. An unknown name
    raises KernelTuningError naming it and `source`, before anything is changed.
    """
    if not caps:
        return {}
    kernels = check_names(caps, source)
    applied: dict[str, int] = {}
    for name, n in caps.items():
        for kernel in kernels[name]:
            if "launch_bounds" in kernel.options:  # Warp refuses both on one kernel
                raise KernelTuningError(
                    f"{source}: {name} sets launch_bounds, which Warp cannot combine with a cap"
                )
            _ORIGINAL.setdefault(id(kernel), (kernel, kernel.options.get("cuda_max_registers")))
            if kernel.options.get("cuda_max_registers") != n:
                kernel.options["cuda_max_registers"] = int(n)
                kernel.module.mark_modified()
            applied[kernel.key] = int(n)
    return applied


def reset_register_caps() -> None:
    """Put back every cap `apply_register_caps` changed in this process (tests)."""
    for kernel, before in list(_ORIGINAL.values()):
        if before is None:
            kernel.options.pop("cuda_max_registers", None)
        else:
            kernel.options["cuda_max_registers"] = before
        kernel.module.mark_modified()
    _ORIGINAL.clear()


def apply_from_env(environ: Mapping[str, str] | None = None) -> dict[str, int]:
    """Make the caps in force equal `DLO_DATA_CUDA_MAX_REGISTERS`.

    Unset or empty in a process that never capped anything: nothing changes and nothing is
    imported. A process that builds several worlds (tests, a Ray actor) gets what the variable
    says at each build: caps set by an earlier build and no longer named are taken back.
    """
    text = (os.environ if environ is None else environ).get(ENV, "")
    caps = parse_caps(text)
    if caps:
        check_names(caps)  # an error changes nothing, not even earlier caps
    if _ORIGINAL:
        reset_register_caps()
    return apply_register_caps(caps) if caps else {}
