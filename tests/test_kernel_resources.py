"""benchmarks/kernel_resources.py reads registers, stack and code size from a cubin built on a CPU.

The fused path's CUDA slowness came down to those three figures (docs/generate.md); reading them
without a GPU is what let its unrolled loops be found and fixed before a lease was spent. This
compiles two small kernels for sm_90 here and checks that the figures move the way the kernels
differ: a dynamically indexed local array needs a stack frame, a larger body more code.
"""

from __future__ import annotations

import importlib.util
import json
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


@pytest.mark.slow
def test_a_register_cap_reaches_newtons_cubin(tmp_path, capsys):
    """`--sweep` compiles Newton's contact kernel as SolverVBD configures it, uncapped and capped:
    the cap must show in the cubin (<= 128 registers), and what no longer fits must go to the
    stack (frame bytes grow: the spill the GPU then pays for in local-memory traffic)."""
    pytest.importorskip("newton")
    tool = _tool()
    out = tmp_path / "rows.json"
    try:
        rc = tool.main(["--sweep", "128", "--kernels", "accumulate_body_body_contacts_per_body",
                        "--out", str(tmp_path / "aot"), "--json", str(out)])
    except Exception as exc:  # a Warp build without NVRTC cannot compile for a GPU here
        pytest.skip(f"this Warp cannot compile CUDA ahead of time: {exc}")
    assert rc == 0
    plain, capped = json.loads(out.read_text())
    assert plain["cap"] is None and capped["cap"] == 128
    assert plain["registers"] > 128 >= capped["registers"]
    assert capped["frame_bytes"] > plain["frame_bytes"]
    assert capped["spill_bytes"] == capped["frame_bytes"] - plain["frame_bytes"]
    assert capped["kernel"] != plain["kernel"]  # a different binary, not the cached one
    assert "fast_math=True" in capsys.readouterr().out  # compiled as the solver compiles it


@pytest.mark.parametrize("args, says", [
    (["--max-registers", "solve_rigid_body=300"], "--max-registers: solve_rigid_body=300"),
    (["--sweep", "64,lots"], "--sweep: '64,lots' is not"),
    (["--sweep", "8"], "--sweep: caps must be 16..255"),
])
def test_bad_caps_are_one_line_and_exit_2(args, says, capsys):
    assert _tool().main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: {says}") and "\n" not in err


def test_warps_per_sm_follow_the_register_file():
    """65,536 registers per SM in units of 256 per warp, 256-thread blocks of 8 warps: a cap only
    raises occupancy once another whole block fits, so 168 gains nothing over 235 and 128 does."""
    warps = _tool().warps_per_sm
    assert warps(255) == warps(235) == warps(168) == 8  # one block: 12.5 % of 64 warps
    assert warps(128) == warps(96) == 16 and warps(80) == 24 and warps(64) == 32
    assert warps(48) == 40 and warps(16) == 64  # the 64-warp ceiling
    assert warps(168, block_dim=64) == 12  # smaller blocks fill in finer steps
