"""The command line's errors: one line on stderr, never a traceback, exit 1 (user), 2 (usage), 3 (internal)."""

import json
import os
import signal
import socket
import subprocess
import sys
from importlib.metadata import version

import pytest
import zenoh

from eyesync.service.server import EyesyncService, ServiceConfig
from eyesync.service.zenoh_io import ZenohOptions
from test_batch_cli import EYESYNC, run
from test_service import free_port
from test_zenoh_config import serving


def one_line(r, status: int) -> str:
    """The single stderr line of a command that failed with exit ``status``."""
    assert r.returncode == status, (r.returncode, r.stderr)
    assert "Traceback" not in r.stderr, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    return lines[0]


def test_solve_out_that_is_a_file_or_under_one(tmp_path):
    a_file = tmp_path / "results"
    a_file.write_text("not a folder")
    log = tmp_path / "any.mcap"
    assert "not a folder" in one_line(run(["solve", str(log), "--out", str(a_file)]), 1)
    # A folder that cannot be made (tests may run as root, so no chmod: a parent that is a file)
    line = one_line(run(["solve", str(log), "--out", str(a_file / "sub")]), 1)
    assert "cannot create the output folder" in line and "sub" in line


@pytest.mark.parametrize("quiet", [False, True])
def test_solve_missing_log_is_one_line(tmp_path, quiet):
    r = run(["solve", str(tmp_path / "missing.mcap"), "--out", str(tmp_path / "out")] + (["--quiet"] if quiet else []))
    line = one_line(r, 1)
    assert "missing.mcap" in line and "No such file" in line


def test_jobs_zero_refused():
    r = run(["solve", "x.mcap", "--out", "unused", "--jobs", "0"])
    assert r.returncode == 2 and "--jobs" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.parametrize("args, expected", [
    (["simdata", "board", "--views", "0"], "n_views"),
    (["simdata", "line", "--speed", "-1"], "speed"),
    (["simdata", "moving-board", "--duration", "1"], "duration"),
])
def test_bad_simulation_values_are_user_errors(tmp_path, args, expected):
    line = one_line(run(args + ["--out", str(tmp_path / "x.mcap")]), 1)
    assert line.startswith(f"eyesync simdata {args[1]}: ") and expected in line
    assert not (tmp_path / "x.mcap").exists()


def test_serve_on_a_port_in_use(tmp_path):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        line = one_line(run(["serve", "--robot", "p1", "--listen", f"tcp/127.0.0.1:{port}",
                             "--log-dir", str(tmp_path)]), 1)
    assert "Address already in use" in line and str(port) in line and ".rs:" not in line
    # Its log folder is free again: the log process it started was closed, not left holding the lock.
    with serving(["--robot", "p1", "--listen", f"tcp/127.0.0.1:{free_port()}", "--log-dir", str(tmp_path)]):
        pass


@pytest.mark.parametrize("endpoint, expected", [
    ("garbage", "<protocol>/<address>"),
    ("tls/127.0.0.1:{port}", "TLS"),  # no certificate, no key
    ("nosuchproto/127.0.0.1:{port}", "nosuchproto"),
])
def test_serve_bad_endpoint(endpoint, expected):
    line = one_line(run(["serve", "--robot", "p2", "--listen", endpoint.format(port=free_port())]), 1)
    assert line.startswith("eyesync serve: ") and expected in line and ".rs:" not in line


def test_internal_error_is_one_line_exit_3_with_the_way_to_its_traceback():
    # An injected bug: a command function that raises what no command expects.
    code = ("import sys, clients.cli as cli\n"
            "def broken(args): raise KeyError('injected')\n"
            "cli._cmd_query = broken\n"
            "sys.exit(cli.main(['query']))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    line = one_line(r, 3)
    assert "internal error" in line and "KeyError" in line and "EYESYNC_DEBUG=1" in line
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                       env={**os.environ, "EYESYNC_DEBUG": "1"})
    assert r.returncode == 3 and "Traceback" in r.stderr and "injected" in r.stderr


def test_version_and_defaults_in_help():
    r = run(["--version"])
    assert r.returncode == 0 and r.stdout.strip() == f"eyesync {version('eyesync')}"
    for args, default in [(["solve"], None), (["simdata", "board"], "(default: 10)"),
                          (["simdata", "line"], "(default: 0.7)"), (["simdata", "moving-board"], "(default: 30.0)"),
                          (["export"], None), (["serve"], "(default: 0.33)"), (["query"], "(default: robot1)"),
                          (["demo"], "(default: eyesync-demo)")]:
        r = run(args + ["--help"])
        assert r.returncode == 0, r.stderr
        assert "(default:" in r.stdout or args in (["solve"], ["export"]), (args, r.stdout)
        if default:
            assert default in " ".join(r.stdout.split()), (args, r.stdout)


def test_serve_without_log_dir_warns_that_nothing_is_kept():
    with serving(["--robot", "w1", "--listen", f"tcp/127.0.0.1:{free_port()}"]) as proc:
        pass
    assert "WARNING" in proc.err and "NOTHING IS KEPT" in proc.err and "--log-dir" in proc.err


def test_estimate_before_the_first_is_a_json_error_reply():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = ServiceConfig(robot="ne", zenoh=ZenohOptions(listen=[endpoint]))
    with EyesyncService(cfg), zenoh.open(ZenohOptions(connect=[endpoint]).config()) as s:
        replies = []
        for _ in range(40):
            replies = list(s.get("eyesync/ne/estimate", timeout=0.5))
            if replies:
                break
        assert len(replies) == 1 and replies[0].ok is None
        err = replies[0].err
        assert str(err.encoding) == "application/json"
        assert "no estimate yet" in json.loads(err.payload.to_bytes())["error"]
        r = run(["query", "--robot", "ne", "--connect", endpoint])
    assert one_line(r, 1) == "eyesync query: estimate: no estimate yet: waiting for a Setup and camera data"


def test_query_watch_waits_for_the_first_estimate_and_ends_on_ctrl_c():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with EyesyncService(ServiceConfig(robot="wq", zenoh=ZenohOptions(listen=[endpoint]))):
        proc = subprocess.Popen(EYESYNC + ["query", "--robot", "wq", "--connect", endpoint, "--watch", "--json",
                                           "--period", "0.1"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)
        try:
            lines = [json.loads(proc.stdout.readline()) for _ in range(2)]  # the watch goes on after the first
            proc.send_signal(signal.SIGINT)
            out, err = proc.communicate(timeout=60)  # a loaded machine: the query in flight, the session closed
        finally:
            if proc.poll() is None:
                proc.kill()
    assert all("no estimate yet" in line["error"] for line in lines), lines
    assert proc.returncode == 0 and "Traceback" not in err, err
