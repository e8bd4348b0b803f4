"""benchmarks/kernel_resources.py reads registers, stack and code size from a cubin built on a CPU.

The fused path's CUDA slowness came down to those three figures (docs/generate.md); reading them
without a GPU is what let its unrolled loops be found and fixed before a lease was spent. This
compiles two small kernels for sm_90 here and checks that the figures move the way the kernels
differ: a dynamically indexed local array needs a stack frame, a larger body more code.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

wp = pytest.importorskip("warp")

REPO = Path(__file__).resolve().parents[1]


def _tool():
    spec = importlib.util.spec_from_file_location("kernel_resources",
                                                  REPO / "benchmarks" / "kernel_resources.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@wp.kernel(module="unique", enable_backward=False)
def _plain(a: wp.array[float]):
    i = wp.tid()
    a[i] = a[i] * 2.0


@wp.kernel(module="unique", enable_backward=False)
def _local_array(a: wp.array[float], k: wp.array[int]):
    i = wp.tid()
    m = wp.mat44(a[i], 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0, 11.0, 12.0, 13.0,
                 14.0, 15.0)
    for _r in range(4):
        m = m * m + wp.identity(n=4, dtype=float)
    j = k[i]  # a runtime index into a matrix: it must live in local memory
    a[i] = m[j % 4, (j + 1) % 4]


def test_registers_stack_and_code_size_come_from_an_sm90_cubin(tmp_path):
    tool = _tool()
    wp.init()
    rows = {}
    for name, kernel in (("plain", _plain), ("local", _local_array)):
        try:
            paths = wp.compile_aot_module(kernel.module, arch=90, module_dir=tmp_path / name,
                                          use_ptx=False)
        except Exception as exc:  # a Warp build without NVRTC cannot compile for a GPU here
            pytest.skip(f"this Warp cannot compile CUDA ahead of time: {exc}")
        (row,) = tool.cubin_kernels(Path(paths[0]))
        rows[name] = row
    plain, local = rows["plain"], rows["local"]
    assert plain["kernel"].startswith("_plain") and local["kernel"].startswith("_local_array")
    for row in (plain, local):
        assert 1 <= row["registers"] <= 255 and row["code_bytes"] > 0
    assert plain.get("frame_bytes", 0) == 0
    assert local["frame_bytes"] >= 16 * 4  # the 4x4 float matrix on the stack
    assert local["code_bytes"] > plain["code_bytes"]


def test_a_file_that_is_not_elf_is_refused(tmp_path):
    bad = tmp_path / "x.cubin"
    bad.write_bytes(b"not an elf file at all")
    with pytest.raises(ValueError, match="ELF64"):
        _tool().cubin_kernels(bad)
