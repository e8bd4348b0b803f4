#!/usr/bin/env bash
# Find a Chromium for the viewer's browser test (tests/test_serve_browser.py), never upgrading an
# installed system package for it (scripts/test.sh sources this; tests/test_test_command.py
# runs it with a fake apt-get):
#   1. DLO_DATA_CHROMIUM, or a chromium on PATH;
#   2. Playwright's own build, downloaded into $PLAYWRIGHT_BROWSERS_PATH (no root),
#      if it starts here (it needs the usual X/NSS libraries);
#   3. as root with apt-get: Debian's chromium, only when `apt-get install -s` shows that no
#      installed package would be upgraded on the way (a fresh Debian image upgraded systemd
#      and perl for it), installed with --no-install-recommends --no-upgrade;
#   otherwise one line says why the browser test will be skipped.
note() { echo "test.sh: $*"; }
playwright_chromium() {  # Playwright's build, if it is (or can be) here and starts
    timeout 300 python3 -m playwright install chromium >/dev/null 2>&1 || return 1  # offline: fails in seconds
    python3 - <<'PYEOF' 2>/dev/null
from playwright.sync_api import sync_playwright
with sync_playwright() as p:
    path = p.chromium.executable_path
    p.chromium.launch(headless=True).close()
print(path)
PYEOF
}
if [ -z "${DLO_DATA_CHROMIUM:-}" ] && ! command -v chromium >/dev/null 2>&1 \
        && ! command -v chromium-browser >/dev/null 2>&1; then
    if found="$(playwright_chromium)" && [ -n "$found" ]; then
        export DLO_DATA_CHROMIUM="$found"
        note "browser test: Playwright's Chromium ($found)"
    elif [[ $(id -u) == 0 ]] && command -v apt-get >/dev/null; then
        apt-get update -qq || true
        # 'Inst NAME [OLD] (NEW ...)': an installed package apt would upgrade on the way
        upgrades="$(apt-get install -s --no-install-recommends chromium 2>/dev/null \
                    | awk '/^Inst [^ ]+ \[/ {print $2}' | tr '\n' ' ')"
        if [ -z "$upgrades" ]; then
            if DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
                    --no-upgrade chromium >/dev/null; then
                note "browser test: installed Debian's chromium (no installed package upgraded)"
            else
                note "browser test SKIPPED: apt-get could not install chromium"
            fi
        else
            note "browser test SKIPPED: Debian's chromium would upgrade installed packages" \
                 "($upgrades); not installed. Install a Chromium yourself, or set" \
                 "DLO_DATA_CHROMIUM=/path/to/chromium"
        fi
    else
        note "browser test SKIPPED: no Chromium (none on PATH, Playwright's would not start," \
             "not root for apt-get); set DLO_DATA_CHROMIUM=/path/to/chromium"
    fi
fi

