"""Registers, stack frame and code size of the generation kernels for a GPU, compiled on a CPU.

The fused path's CUDA profile (docs/generate.md) came down to three resources: registers per
thread (occupancy), local-memory stack (spills) and machine-code size (instruction-cache misses).
All three are fixed at compile time, so they can be read from the compiled binary without a GPU:
Warp compiles a module ahead of time for a named architecture (`wp.compile_aot_module`, NVRTC is
inside the warp-lang wheel), and the cubin is an ELF file whose per-kernel sections carry them.
That lets a kernel change be judged on a CPU-only machine before a GPU lease is spent on it.

    python benchmarks/kernel_resources.py                     # the fused path, sm_90 (H100/H200)
    python benchmarks/kernel_resources.py --module newton     # Newton's contact kernel
    python benchmarks/kernel_resources.py --module newton-solve  # Newton's body solve
    python benchmarks/kernel_resources.py --module rope-solve    # its ROD-only version
    python benchmarks/kernel_resources.py --module newton-duals  # Newton's joint duals
    python benchmarks/kernel_resources.py --module rope-duals    # their ROD-only version
    python benchmarks/kernel_resources.py --json out.json
    python benchmarks/kernel_resources.py --max-registers accumulate_body_body_contacts_per_body=128
    python benchmarks/kernel_resources.py --sweep 64,96,128,168   # Newton's 4 hot kernels, a table

`--max-registers name=N,...` caps Newton kernels the way `DLO_DATA_CUDA_MAX_REGISTERS` does at
generation time (dlo_data/sim/kernel_tuning.py) and prints the capped kernels. `--sweep` compiles
each of Newton's hot kernels (`--kernels` to choose) uncapped and at each cap, and prints
registers, frame bytes, spill (frame bytes above the uncapped kernel's) and code size: what a cap
costs in local-memory traffic before a GPU times it.

Where the figures come from: a cubin's `.text.<kernel>` section is the kernel's code (its size
is the code size; its `sh_info` is the kernel's symbol index) and the global `.nv.info` section
holds per-symbol attribute records: EIATTR_REGCOUNT (0x2f, registers per thread) and
EIATTR_FRAME_SIZE (0x11, bytes of local memory per thread: the spill and local-array stack).
"""

from __future__ import annotations

import argparse
import json
import struct
import sys
import time
from pathlib import Path

EIATTR_NAMES = {
    0x2F: "registers", 0x11: "frame_bytes", 0x12: "min_stack_bytes", 0x23: "max_stack_bytes",
}


def _sections(blob: bytes) -> dict[str, tuple[int, int, int]]:
    """ELF64 section name -> (offset, size, sh_info)."""
    if blob[:4] != b"\x7fELF" or blob[4] != 2:
        raise ValueError("not an ELF64 file")
    shoff = struct.unpack_from("<Q", blob, 0x28)[0]
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", blob, 0x3A)
    headers = []
    for i in range(shnum):
        base = shoff + i * shentsize
        name, _type, _flags, _addr, offset, size, _link, info = struct.unpack_from(
            "<IIQQQQII", blob, base
        )
        headers.append((name, offset, size, info))
    str_off = headers[shstrndx][1]
    out = {}
    for name, offset, size, info in headers:
        end = blob.index(b"\0", str_off + name)
        out[blob[str_off + name : end].decode()] = (offset, size, info)
    return out


def _global_info(data: bytes) -> dict[int, dict[str, int]]:
    """Symbol index -> the per-function EIATTR values in the cubin's global `.nv.info` section.

    Records are (format byte, attribute byte, payload); the ones read here are EIFMT_SVAL
    (format 4) with a (symbol index, value) pair.
    """
    found: dict[int, dict[str, int]] = {}
    i = 0
    while i + 2 <= len(data):
        fmt, attr = data[i], data[i + 1]
        i += 2
        if fmt == 1:  # EIFMT_NVAL: no value
            continue
        if fmt == 2:  # EIFMT_BVAL: one byte
            i += 1
            continue
        if fmt == 3:  # EIFMT_HVAL: two bytes
            i += 2
            continue
        if fmt != 4:
            break
        size = struct.unpack_from("<H", data, i)[0]
        payload = data[i + 2 : i + 2 + size]
        i += 2 + size
        if attr in EIATTR_NAMES and len(payload) == 8:
            symbol, value = struct.unpack("<II", payload)
            found.setdefault(symbol, {})[EIATTR_NAMES[attr]] = int(value)
    return found


def cubin_kernels(path: Path) -> list[dict]:
    """One row per kernel entry point in a cubin: registers, frame bytes, code bytes."""
    blob = path.read_bytes()
    sections = _sections(blob)
    info = sections.get(".nv.info")
    attrs = _global_info(blob[info[0] : info[0] + info[1]]) if info else {}
    rows = []
    for name, (_offset, size, symbol) in sorted(sections.items()):
        if not name.startswith(".text.") or "_cuda_kernel_" not in name:
            continue
        row = {"kernel": name[len(".text.") :], "code_bytes": size}
        row.update(attrs.get(symbol, {}))
        rows.append(row)
    return rows


MODULES = ("fused", "newton", "newton-solve", "newton-duals", "rope-solve", "rope-duals")


def _module(which: str):
    if which == "fused":
        from dlo_data.sim import fused

        return fused.fused_iterations.module
    from newton._src.solvers.vbd import rigid_vbd_kernels as rk

    if which == "newton":  # the contact kernel: 51.5 % of a substep on an H100
        return rk.accumulate_body_body_contacts_per_body.module
    if which == "newton-solve":  # the body solve: 30.2 %
        return rk.create_solve_rigid_body(False).module
    if which == "newton-duals":  # the joint duals: 7.8 %
        return rk.update_duals_joint.module
    if which in ("rope-solve", "rope-duals"):  # DLO_DATA_ROPE_KERNELS=1 (sim/rod_kernels.py)
        from dlo_data.sim.rod_kernels import adopt_options, rope_kernels

        solve, duals = rope_kernels()
        adopt_options(solve, rk.create_solve_rigid_body(False))  # the solver's fast_math etc.
        adopt_options(duals, rk.update_duals_joint)
        return (solve if which == "rope-solve" else duals).module
    raise SystemExit(f"error: --module must be one of {', '.join(MODULES)}, not {which!r}")


def _compile(module, arch: int, out: Path) -> tuple[list[dict], float]:
    """AOT-compile one module for sm_<arch>; its forward kernels' rows and the seconds it took."""
    import warp as wp

    t0 = time.perf_counter()
    paths = wp.compile_aot_module(module, arch=arch, module_dir=out, use_ptx=False)
    seconds = time.perf_counter() - t0
    rows = [r for path in paths for r in cubin_kernels(Path(path))
            if r["kernel"].endswith("_cuda_kernel_forward")]
    return rows, seconds


def _rope_kernel(name: str):
    """The Newton kernel object a rope world launches under this function name (for
    solve_rigid_body: the variant without tendons, `model.tendon_count == 0`)."""
    from newton._src.solvers.vbd import rigid_vbd_kernels as rk

    from dlo_data.sim.kernel_tuning import newton_kernels

    if name == "solve_rigid_body":
        return rk.create_solve_rigid_body(False)
    return newton_kernels()[name][0]


def configure_like_the_solver() -> dict:
    """Build a one-rope forwarddlo world on CPU, so Newton's kernel modules carry the options
    `SolverVBD` sets when it is built (fast_math on the body solve and the joint duals,
    deterministic off): the cubin compiled here is then the one a generation run loads.
    Returns the body solve's module options, for the record."""
    from dlo_data.sim.recipe import load_recipe
    from dlo_data.sim.world import build_world

    world = build_world(load_recipe("forwarddlo"), 1, "cpu")
    return dict(world.solver._solve_rigid_body_kernel.module.options)


def _print_rows(rows: list[dict]) -> None:
    for row in rows:
        print(
            f"{row['kernel'][:60]:60s} regs {row.get('registers', -1):3d}"
            f"  frame {row.get('frame_bytes', 0):6d} B  code {row['code_bytes'] / 1024:8.1f} KiB"
        )


def warps_per_sm(registers: int, block_dim: int = 256) -> int:
    """Resident warps per SM on sm_80/sm_90 for a register count, at a block size (registers
    are the only limit here: these kernels use no shared memory). Per SM: 65,536 registers,
    allocated per warp in units of 256, at most 64 warps and 32 blocks. Newton launches its rigid
    kernels with 256 threads per block at W = 2048 (`_select_rigid_block_dim`), so a block is
    8 warps and a cap only helps once a second block fits: at <= 128 registers."""
    warps_per_block = -(-block_dim // 32)
    per_warp = -(-registers * 32 // 256) * 256
    blocks = min(65536 // (per_warp * warps_per_block), 32, 64 // warps_per_block)
    return blocks * warps_per_block


def sweep(names: list[str], caps: list[int | None], arch: int, out: Path,
          block_dim: int = 256) -> list[dict]:
    """Each kernel uncapped and at each cap: registers, frame, spill and code bytes."""
    from dlo_data.sim.kernel_tuning import apply_register_caps, reset_register_caps

    rows: list[dict] = []
    print(f"{'kernel':40s} {'cap':>5s} {'regs':>5s} {'frame B':>8s} {'spill B':>8s} "
          f"{'code KiB':>9s} {'warps/SM':>8s} {'compile s':>9s}", flush=True)
    for name in names:
        base_frame = None
        for cap in [None, *[c for c in caps if c is not None]]:
            reset_register_caps()
            if cap is not None:
                apply_register_caps({name: cap})
            (row, *_), seconds = _compile(_rope_kernel(name).module, arch, out)
            frame = row.get("frame_bytes", 0)
            if base_frame is None:
                base_frame = frame
            warps = warps_per_sm(row["registers"], block_dim)
            rows.append({"name": name, "cap": cap, **row, "frame_bytes": frame,
                         "spill_bytes": frame - base_frame, "warps_per_sm": warps,
                         "block_dim": block_dim, "arch": arch, "compile_s": round(seconds, 1)})
            print(f"{name:40s} {cap or '-':>5} {row.get('registers', -1):>5d} {frame:>8d} "
                  f"{frame - base_frame:>8d} {row['code_bytes'] / 1024:>9.1f} {warps:>8d} "
                  f"{seconds:>9.1f}", flush=True)
    reset_register_caps()
    return rows


def _fail(message: str) -> int:
    print(f"error: {message}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--module", default="fused", choices=MODULES,
                   help="fused (our path), newton (its contact kernel), newton-solve (body "
                        "solve), newton-duals (joint duals), rope-solve / rope-duals (their "
                        "ROD-only versions, DLO_DATA_ROPE_KERNELS=1)")
    p.add_argument("--max-registers", metavar="NAME=N,...",
                   help="cap Newton kernels by function name and print those kernels")
    p.add_argument("--sweep", metavar="N,N,...",
                   help="caps to compare, e.g. 64,96,128,168: a table per Newton hot kernel")
    p.add_argument("--kernels", metavar="NAME,...",
                   help="the Newton kernels --sweep compiles (default: the four hot ones)")
    p.add_argument("--block-dim", type=int, default=256,
                   help="threads per block for --sweep's warps/SM column (Newton's at W = 2048)")
    p.add_argument("--arch", type=int, default=90, help="CUDA compute capability (90: H100/H200)")
    p.add_argument("--out", type=Path, default=Path("/tmp/dlo-kernel-resources"))
    p.add_argument("--json", type=Path, help="write the rows here")
    a = p.parse_args(argv)
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from dlo_data.sim.kernel_tuning import (
        HOT_KERNELS,
        MAX_REGISTERS,
        MIN_REGISTERS,
        KernelTuningError,
        apply_register_caps,
        check_names,
        parse_caps,
    )

    caps_sweep: list[int | None] = []
    if a.sweep:
        try:
            caps_sweep = [int(c) for c in a.sweep.split(",") if c.strip()]
        except ValueError:
            return _fail(f"--sweep: {a.sweep!r} is not a comma-separated list of integers")
        bad = [c for c in caps_sweep if not MIN_REGISTERS <= c <= MAX_REGISTERS]
        if bad or not caps_sweep:
            return _fail(f"--sweep: caps must be {MIN_REGISTERS}..{MAX_REGISTERS}, not {a.sweep!r}")
    try:
        caps = parse_caps(a.max_registers, source="--max-registers")
    except KernelTuningError as exc:
        return _fail(str(exc))
    import warp as wp

    wp.config.quiet = True
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    if a.sweep or caps or a.module != "fused":
        opts = configure_like_the_solver()
        print(f"Newton's modules as SolverVBD sets them (body solve: fast_math="
              f"{opts.get('fast_math')}, deterministic={opts.get('deterministic')})", flush=True)
    if a.sweep:
        names = [n.strip() for n in (a.kernels or ",".join(HOT_KERNELS)).split(",") if n.strip()]
        try:
            check_names(names, source="--kernels")
        except KernelTuningError as exc:
            return _fail(str(exc))
        rows = sweep(names, caps_sweep, a.arch, a.out, a.block_dim)
    elif caps:
        try:
            apply_register_caps(caps, source="--max-registers")
        except KernelTuningError as exc:
            return _fail(str(exc))
        rows = []
        for name, n in caps.items():
            found, seconds = _compile(_rope_kernel(name).module, a.arch, a.out)
            rows += [{"name": name, "cap": n, **r, "arch": a.arch, "compile_s": round(seconds, 1)}
                     for r in found]
        _print_rows(rows)
    else:
        found, seconds = _compile(_module(a.module), a.arch, a.out)
        rows = [{**r, "arch": a.arch, "compile_s": round(seconds, 1)} for r in found]
        _print_rows(rows)
        print(f"compiled for sm_{a.arch} in {seconds:.1f} s (this machine)")
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
