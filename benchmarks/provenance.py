"""Where a benchmark figure came from: the commit (and whether the tree differed from it), the machine."""

from __future__ import annotations

import datetime
import hashlib
import json
import os
import platform
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def git_describe(repo: Path = REPO) -> str:
    """``git <sha>`` plus a digest of uncommitted changes and a count of untracked files, if any."""
    def git(*cmd: str) -> str:
        return subprocess.run(["git", *cmd], cwd=repo, capture_output=True, text=True, timeout=10, check=True).stdout

    try:
        head, diff = git("rev-parse", "--short", "HEAD").strip(), git("diff", "HEAD")
        untracked = git("ls-files", "--others", "--exclude-standard").split()
    except (OSError, subprocess.SubprocessError):
        return "git: unknown"
    out = f"git {head}"
    if diff:
        out += f" + uncommitted changes (diff sha1 {hashlib.sha1(diff.encode()).hexdigest()[:10]})"
    if untracked:
        out += f" + {len(untracked)} untracked file(s)"
    return out


def machine() -> str:
    """Host, architecture, OS release and Python version, one line."""
    return (f"{platform.node()} {platform.machine()} {platform.system()} {platform.release()}, "
            f"Python {platform.python_version()}")


def nproc() -> int:
    """CPUs this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()


def command_line(script: str, argv: list[str]) -> str:
    """``python benchmarks/<script> ARGS`` with paths inside the repository (or the data folder beside it)
    written relative to the repository root, so a committed result names no machine's folders."""
    return (f"python benchmarks/{script} " + shlex.join(portable_text(a) for a in argv)).strip()


def run_meta(script: str, argv: list[str], git: str, runtime_s: float, **extra) -> dict:
    """The ``meta`` of a benchmark's JSON: its command line, date, machine, CPUs, load, commit, run time."""
    return {"command": command_line(script, argv),
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "machine": machine(), "nproc": nproc(),
            "load_average": os.getloadavg() if hasattr(os, "getloadavg") else None,
            "git": git, "runtime_s": runtime_s, **extra}


def portable_text(text: str) -> str:
    """``text`` with this machine's folders replaced: the repository (by nothing), the data folder beside it
    (``../shared/``) and the temporary folder (``$TMPDIR/``: the runs' work folders), so that a committed
    result names no machine's paths."""
    for root, name in ((REPO, ""), (REPO.parent / "shared", "../shared/"), (Path(tempfile.gettempdir()), "$TMPDIR/")):
        text = text.replace(str(root) + os.sep, name)
    return text


def write_json(path: Path, result: dict, **dumps) -> None:
    """``result`` as indented JSON at ``path`` (folders made as needed), its paths made portable."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(portable_text(json.dumps(result, indent=1, **dumps)) + "\n")


def finish(result: dict, script: str, argv: list[str] | None, t0: float, json_path: Path) -> int:
    """Add the run's ``meta`` (``run_meta``; ``t0``: ``time.perf_counter()`` at its start) to ``result``, write
    it as JSON to ``json_path`` (folders made as needed) and say so; 0, the script's exit status."""
    result["meta"] = run_meta(script, argv if argv is not None else sys.argv[1:], git_describe(),
                              round(time.perf_counter() - t0, 1))
    write_json(json_path, result)
    print(f"wrote {json_path}")
    return 0


def write_results(result: dict, report: str, json_path: Path, markdown_path: Path) -> None:
    """The result as JSON and its report as Markdown (folders made as needed)."""
    write_json(json_path, result)
    markdown_path.parent.mkdir(parents=True, exist_ok=True)
    markdown_path.write_text(report if report.endswith("\n") else report + "\n")
