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
    python benchmarks/kernel_resources.py --json out.json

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


def _module(which: str):
    if which == "fused":
        from dlo_data.sim import fused

        return fused.fused_iterations.module
    from newton._src.solvers.vbd import rigid_vbd_kernels as rk

    if which == "newton":  # the contact kernel: 51.5 % of a substep on an H100
        return rk.accumulate_body_body_contacts_per_body.module
    if which == "newton-solve":  # the body solve: 30.2 %
        return rk.create_solve_rigid_body(False).module
    raise SystemExit(f"error: --module must be fused, newton or newton-solve, not {which!r}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--module", default="fused",
                   help="fused (our path), newton (its contact kernel), newton-solve (body solve)")
    p.add_argument("--arch", type=int, default=90, help="CUDA compute capability (90: H100/H200)")
    p.add_argument("--out", type=Path, default=Path("/tmp/dlo-kernel-resources"))
    p.add_argument("--json", type=Path, help="write the rows here")
    a = p.parse_args(argv)
    import warp as wp

    wp.config.quiet = True
    wp.init()
    module = _module(a.module)
    t0 = time.perf_counter()
    paths = wp.compile_aot_module(module, arch=a.arch, module_dir=a.out, use_ptx=False)
    seconds = time.perf_counter() - t0
    rows = []
    for path in paths:
        for row in cubin_kernels(Path(path)):
            rows.append({**row, "arch": a.arch, "compile_s": round(seconds, 1)})
    for row in rows:
        print(
            f"{row['kernel'][:60]:60s} regs {row.get('registers', -1):3d}"
            f"  frame {row.get('frame_bytes', 0):6d} B  code {row['code_bytes'] / 1024:8.1f} KiB"
        )
    print(f"compiled for sm_{a.arch} in {seconds:.1f} s (this machine)")
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
