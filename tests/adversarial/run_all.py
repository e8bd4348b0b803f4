"""The adversarial re-run of issue 33, every class in turn, and its table in Markdown.

    python tests/adversarial/run_all.py [CLASS ...]

(each class script runs with the repository, tests/ and this folder on PYTHONPATH; to run one
alone, set that PYTHONPATH the same way.)

Classes: storage (injected ENOSPC/EIO at spread call positions of release/export --overwrite,
in-place upgrade, ingest), fulldisk (real ENOSPC on small tmpfs mounts: needs root to mount;
skipped otherwise), sigkill (SIGKILL at spread call positions), workers (SIGKILL of
`ingest --workers 2` and `release -j 2` parents), corruption, concurrency, service, ingest.
Each writes $DLO_ADV_DIR/result-NAME.json (every case with its outcome); a few minutes each on
a 2-core machine. Not collected by pytest: the suite keeps the focused tests these found.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from common import ENV, OUT, REPO, TESTS

HERE = Path(__file__).resolve().parent
CLASSES = {
    "storage": ("storage.py", "faults", "storage"),
    "fulldisk": ("storage.py", "disk", "fulldisk"),
    "sigkill": ("storage.py", "kill", "sigkill"),
    "workers": ("kill_extra.py", None, "sigkill-workers"),
    "corruption": ("corrupt.py", None, "corruption"),
    "concurrency": ("concur.py", None, "concurrency"),
    "service": ("service.py", None, "service"),
    "ingest": ("ingest_hostile.py", None, "ingest"),
}


def main(names: list[str]) -> int:
    rows = []
    for name in names or list(CLASSES):
        script, arg, result = CLASSES[name]
        cmd = [sys.executable, "-W", "ignore", str(HERE / script), *([arg] if arg else [])]
        print(f"== {name}", flush=True)
        env = {**ENV, "PYTHONPATH": os.pathsep.join([str(REPO), str(TESTS), str(HERE)])}
        subprocess.run(cmd, env=env, check=False)
        p = OUT / f"result-{result}.json"
        if p.exists():
            rows.append(json.loads(p.read_text())["summary"])
    keys = ("cases", "handled", "traceback", "hang", "silent_wrong", "lost")
    print("| class | " + " | ".join(keys) + " |")
    print("|---" * (len(keys) + 1) + "|")
    for r in rows:
        print(f"| {r['class']} | " + " | ".join(str(r[k]) for k in keys) + " |")
    return 0 if all(r["cases"] == r["handled"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
