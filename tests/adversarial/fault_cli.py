"""`fault_cli.py FN AT CODE ARGS...`: dlo-data ARGS with os.FN's AT-th call failing (EIO,
ENOSPC) or SIGKILLing (KILL); FN `count` writes the call counts of a clean run."""

import atexit
import errno
import json
import os
import sys
from pathlib import Path

sys.path[:0] = [str(Path(__file__).resolve().parents[2]), str(Path(__file__).resolve().parents[1])]
from _faults import KILL, inject  # noqa: E402

fn, at, code = sys.argv[1], int(sys.argv[2]), sys.argv[3]
code = {"EIO": errno.EIO, "ENOSPC": errno.ENOSPC, "KILL": KILL}[code]
sys.argv = ["dlo-data", *sys.argv[4:]]
from dlo_data.cli import main  # noqa: E402

ctx = inject(None if fn == "count" else fn, at=at, code=code)
calls = ctx.__enter__()
if fn == "count":
    atexit.register(lambda: Path(os.environ["DLO_ADV_COUNTS"]).write_text(json.dumps(calls.counts)))
main()
