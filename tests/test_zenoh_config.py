"""Zenoh configuration files (``--zenoh-config``, ``ZENOH_CONFIG``) on real sessions over loopback."""

import contextlib
import json
import os
import signal
import subprocess

import zenoh

from eyesync.service.zenoh_io import DEFAULT_ENDPOINT, ZenohOptions, open_session
from test_batch_cli import EYESYNC, run
from test_service import free_port, wait_for


def write_config(path, **sections) -> str:
    """A Zenoh json5 config: multicast scouting off (as on loopback tests), plus ``sections``."""
    body = {"scouting": {"multicast": {"enabled": False}}, **sections}
    # json5 proper (a comment, unquoted keys would do too): Zenoh's own format, not JSON only
    path.write_text("// eyesync test config\n" + json.dumps(body, indent=1) + "\n")
    return str(path)


@contextlib.contextmanager
def serving(args, env=None, timeout=60.0):
    """``eyesync serve ARGS`` as a subprocess, up (its first stdout line read); SIGTERM on exit.

    Yields the process; after the block its exit status is checked and its output kept in
    ``proc.out`` and ``proc.err``.
    """
    proc = subprocess.Popen(EYESYNC + ["serve"] + args, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env={**os.environ, **(env or {})})
    try:
        first = proc.stdout.readline()
        assert "eyesync serving" in first, (first, proc.stderr.read() if proc.poll() is not None else "")
        yield proc
        proc.send_signal(signal.SIGTERM)
        proc.out, proc.err = proc.communicate(timeout=timeout)
        assert proc.returncode == 0, proc.err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)


def status_through(endpoint: str, robot: str) -> dict | None:
    """The service's status, asked by a session that only connects to ``endpoint`` (None: no answer)."""
    with zenoh.open(ZenohOptions(connect=[endpoint]).config()) as s:
        for _ in range(40):
            for reply in s.get(f"eyesync/{robot}/status", timeout=0.5):
                if reply.ok is not None:
                    return json.loads(reply.ok.payload.to_bytes())
    return None


def test_config_file_listen_endpoint_is_honoured(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = write_config(tmp_path / "service.json5", mode="peer", listen={"endpoints": [endpoint]})
    with serving(["--robot", "zc1", "--zenoh-config", cfg, "--log-dir", str(tmp_path / "logs")]):
        status = status_through(endpoint, "zc1")
    assert status is not None and "accepted" in status


def test_zenoh_config_env_is_honoured_by_serve_and_query(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    service_cfg = write_config(tmp_path / "service.json5", listen={"endpoints": [endpoint]})
    client_cfg = write_config(tmp_path / "client.json5", mode="peer", connect={"endpoints": [endpoint]})
    with serving(["--robot", "zc2", "--log-dir", str(tmp_path / "logs")], env={"ZENOH_CONFIG": service_cfg}):
        assert status_through(endpoint, "zc2") is not None
        # The query finds the service through its own ZENOH_CONFIG: it answers (no estimate yet, no data),
        # where a query that reached nothing would say that no service answered.
        r = run(["query", "--robot", "zc2", "--status"], env={**os.environ, "ZENOH_CONFIG": client_cfg})
        assert r.returncode == 1, r.stderr
        assert "no estimate yet" in r.stderr and "no eyesync service answered" not in r.stderr
        # Its command-line --connect goes on top of the file: a port where nothing listens finds nothing.
        r = run(["query", "--robot", "zc2", "--connect", f"tcp/127.0.0.1:{free_port()}"],
                env={**os.environ, "ZENOH_CONFIG": client_cfg})
        assert r.returncode == 1 and "no eyesync service answered" in r.stderr, r.stderr


def test_command_line_endpoints_go_on_top_of_the_file(tmp_path):
    in_file, on_top = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    cfg = write_config(tmp_path / "client.json5", mode="client", listen={"endpoints": [in_file]})
    options = ZenohOptions(listen=[on_top], config_file=cfg)
    c = options.config()
    assert json.loads(c.get_json("listen/endpoints")) == [on_top]
    assert json.loads(c.get_json("mode")) == "client"  # the file's mode, none given on top
    assert json.loads(ZenohOptions(mode="peer", config_file=cfg).config().get_json("mode")) == "peer"
    # A session opened from it listens where the command line said, not where the file did.
    peer = ZenohOptions(mode="peer", listen=[on_top], config_file=cfg)
    with open_session(peer) as s:
        s.declare_queryable("zc/top", lambda q: q.reply(q.key_expr, b"here"))
        with zenoh.open(ZenohOptions(connect=[on_top]).config()) as other:
            assert wait_for(lambda: any(r.ok is not None for r in other.get("zc/top", timeout=0.5)), timeout=10)


def test_default_endpoint_is_not_a_zenoh_routers_port():
    # zenohd and rmw_zenohd listen on 7447; the service on the same host must not take it.
    assert not DEFAULT_ENDPOINT.endswith(":7447")
    assert json.loads(ZenohOptions(listen=[DEFAULT_ENDPOINT]).config().get_json("scouting/multicast/enabled")) is False


def test_bad_or_missing_config_is_one_line_exit_1(tmp_path):
    bad = tmp_path / "bad.json5"
    bad.write_text('{ mode: "peer", listen: { endpoints: [garbage')  # Zenoh's error for it spans 6 lines
    unknown = write_config(tmp_path / "unknown.json5", no_such_section=1)
    cases = [
        (["serve", "--zenoh-config", str(bad)], {}, "bad.json5"),
        (["serve", "--zenoh-config", unknown], {}, "no_such_section"),
        (["serve", "--zenoh-config", str(tmp_path / "missing.json5")], {}, "missing.json5"),
        (["query", "--zenoh-config", str(bad)], {}, "bad.json5"),
        (["serve"], {"ZENOH_CONFIG": str(tmp_path / "missing.json5")}, "ZENOH_CONFIG"),
    ]
    for args, env, expected in cases:
        r = run(args + ["--robot", "zc3"], env={**os.environ, **env})
        assert r.returncode == 1, (args, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and expected in lines[0] and "zenoh config" in lines[0], (args, r.stderr)
        assert ".rs:" not in lines[0]  # Zenoh's Rust source locations are dropped
