"""A lab runs `dlo-data serve` from the shell: it starts, says where, serves, and stops."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest
from _serve_helpers import served_folder


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_help_says_how_a_lab_uses_it():
    out = subprocess.run([sys.executable, "-m", "dlo_data.cli", "serve", "--help"],
                         capture_output=True, text=True, timeout=60,
                         env={**os.environ, "COLUMNS": "100"})
    assert out.returncode == 0, out.stderr
    for words in ("How a lab uses it", "--token", "--host", "--port", "open_dataset",
                  "read-only", "/openapi.json", "DLO_DATA_SERVE_TOKEN"):
        assert words in out.stdout, words


def test_serve_command_serves_with_a_token_from_the_environment(tmp_path):
    lab = served_folder(tmp_path)
    port = _free_port()
    env = {**os.environ, "DLO_DATA_SERVE_TOKEN": "from-env"}
    proc = subprocess.Popen([sys.executable, "-m", "dlo_data.cli", "serve", str(lab),
                             "--port", str(port), "--log-level", "warning"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, text=True)
    try:
        url = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 30
        while True:
            try:
                urllib.request.urlopen(f"{url}/api/health", timeout=1)
            except urllib.error.HTTPError as exc:
                assert exc.code == 401  # up, and the token from the environment is required
                break
            except OSError:
                assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
                assert time.monotonic() < deadline, "dlo-data serve did not come up"
                time.sleep(0.2)
        req = urllib.request.Request(f"{url}/api/datasets",
                                     headers={"Authorization": "Bearer from-env"})
        ids = {d["id"] for d in json.loads(urllib.request.urlopen(req, timeout=10).read())[
            "datasets"]}
        assert ids == {"lab/quick", "lab/real/part1"}
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=15)
    assert f"http://127.0.0.1:{port}/d/lab/quick" in out
    assert "2 dataset(s)" in out


def test_serve_refuses_a_missing_folder(tmp_path):
    out = subprocess.run([sys.executable, "-m", "dlo_data.cli", "serve", str(tmp_path / "nope")],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "not a folder" in out.stderr


def test_serve_with_two_worker_processes(tmp_path):
    lab = served_folder(tmp_path)
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "dlo_data.cli", "serve", str(lab),
                             "--port", str(port), "--workers", "2", "--token", "w2",
                             "--log-level", "warning"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        url = f"http://127.0.0.1:{port}/api/datasets/lab/quick/episodes/3"
        deadline = time.monotonic() + 40
        while True:
            try:
                req = urllib.request.Request(url, headers={"Authorization": "Bearer w2"})
                body = json.loads(urllib.request.urlopen(req, timeout=5).read())
                break
            except OSError:
                assert proc.poll() is None and time.monotonic() < deadline
                time.sleep(0.3)
        assert body["id"] == 3 and len(body["states"]) == 21
        with pytest.raises(urllib.error.HTTPError) as exc:
            urllib.request.urlopen(url, timeout=5)
        assert exc.value.code == 401
    finally:
        proc.terminate()
        proc.wait(timeout=20)


def test_serve_on_a_port_in_use_fails_before_printing_a_url(tmp_path):
    lab = served_folder(tmp_path)
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        out = subprocess.run([sys.executable, "-m", "dlo_data.cli", "serve", str(lab),
                              "--port", str(port)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert "cannot bind" in out.stderr and "http://" not in out.stdout


def test_serve_of_a_folder_without_datasets_says_so(tmp_path):
    out = subprocess.run([sys.executable, "-m", "dlo_data.cli", "serve", str(tmp_path)],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert "no datasets" in out.stderr


def _wait_up(proc: subprocess.Popen, url: str, headers: dict[str, str]) -> dict:
    deadline = time.monotonic() + 40
    while True:
        try:
            req = urllib.request.Request(url, headers=headers)
            return json.loads(urllib.request.urlopen(req, timeout=5).read())
        except urllib.error.HTTPError:
            raise
        except OSError:
            assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
            assert time.monotonic() < deadline, "dlo-data serve did not come up"
            time.sleep(0.2)


def test_serve_reads_the_token_from_a_file_and_keeps_it_out_of_ps(tmp_path):
    lab = served_folder(tmp_path)
    tok = tmp_path / "token"
    tok.write_text("file-t0ken+/=\n")
    tok.chmod(0o600)
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "dlo_data.cli", "serve", str(lab),
                             "--port", str(port), "--token-file", str(tok),
                             "--log-level", "warning"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        url = f"http://127.0.0.1:{port}/api/datasets"
        body = _wait_up(proc, url, {"Authorization": "Bearer file-t0ken+/="})
        assert {d["id"] for d in body["datasets"]} == {"lab/quick", "lab/real/part1"}
        cmdline = (Path("/proc") / str(proc.pid) / "cmdline").read_bytes()
        assert b"file-t0ken" not in cmdline
        with pytest.raises(urllib.error.HTTPError) as exc:
            urllib.request.urlopen(url, timeout=5)
        assert exc.value.code == 401
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=15)
    assert "file-t0ken" not in err and "warning" not in err.lower()


@pytest.mark.parametrize("args,env,words", [
    (["--token", "tökén"], {}, "non-ASCII at character 2"),
    ([], {"DLO_DATA_SERVE_TOKEN": "two words"}, "a space at character 4"),
    (["--token-file", "TOKFILE"], {}, "non-ASCII at character 1"),
    (["--token-file", "MISSING"], {}, "cannot read the token file"),
    (["--token-file", "TOKFILE", "--token", "x"], {}, "not both"),
])
def test_serve_refuses_tokens_that_cannot_travel_in_one_line(tmp_path, args, env, words):
    lab = served_folder(tmp_path)
    (tmp_path / "tok").write_text("ü-token")
    args = [str(tmp_path / "tok") if a == "TOKFILE" else str(tmp_path / "nope")
            if a == "MISSING" else a for a in args]
    out = subprocess.run([sys.executable, "-m", "dlo_data.cli", "serve", str(lab),
                          "--port", str(_free_port()), *args], capture_output=True, text=True,
                         timeout=60, env={**os.environ, **env})
    assert out.returncode == 2, out.stderr
    assert words in out.stderr and "Traceback" not in out.stderr
    assert "tökén" not in out.stderr and "ü-token" not in out.stderr and "http://" not in out.stdout


def test_serve_warns_that_a_token_flag_is_visible_in_ps(tmp_path):
    out = subprocess.run([sys.executable, "-m", "dlo_data.cli", "serve", str(tmp_path),
                          "--token", "abc"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "no datasets" in out.stderr  # nothing served ...
    assert "visible to every user" in out.stderr  # ... and the warning came first
