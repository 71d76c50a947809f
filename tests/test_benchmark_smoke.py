"""Smoke test of benchmarks/handeye_sensitivity.py: one tiny configuration, in-process."""

import importlib.util
import json
import math
from pathlib import Path

BENCHMARK = Path(__file__).resolve().parents[1] / "benchmarks" / "handeye_sensitivity.py"


def _load_benchmark():
    spec = importlib.util.spec_from_file_location("handeye_sensitivity", BENCHMARK)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_benchmark_tiny_grid(tmp_path):
    bench = _load_benchmark()
    out_json, out_md = tmp_path / "out.json", tmp_path / "out.md"
    bench.main(["--trials", "1", "--robots", "nominal", "--mu-a", "0", "--delta-b", "1", "--eta", "5",
                "--jobs", "1", "--json", str(out_json), "--markdown", str(out_md)])

    result = json.loads(out_json.read_text())
    assert set(result) == {"meta", "configs", "checks"}
    assert len(result["configs"]) == 1 and len(result["checks"]) == 3
    config = result["configs"][0]
    assert (config["robot"], config["mu_A_deg"], config["delta_B_px"], config["eta"]) == ("nominal", 0.0, 1.0, 5)
    assert config["trials"] == 1 and config["failures"] == 0
    assert set(config["methods"]) == {"TSAI", "PARK", "HORAUD", "ANDREFF", "DANIILIDIS", "eyesync"}
    numbers = [v for m in config["methods"].values() for k, v in m.items() if k != "n"]
    numbers += [v for bound in config["crb"].values() for v in bound.values()]
    numbers += list(config["eyesync"].values())
    assert all(isinstance(x, float) and math.isfinite(x) for x in numbers)
    assert set(config["crb"]) == {"model", "fixed"} and set(config["eyesync"]) >= {"sigma_T_mm", "nees", "solve_s"}
    assert config["methods"]["eyesync"]["U_T_mm"] < 1.0
    assert "## Checks" in out_md.read_text()


# --- benchmarks/service_load.py ---------------------------------------------------------------

SERVICE_LOAD = BENCHMARK.parent / "service_load.py"


def _tiny_line_log(tmp_path):
    """A three-phase log without phase 2: 4 board views, 2 laps, 1 kHz joints (8.7 s simulated)."""
    from eyesync.clients.simfiles import write_simulation
    from eyesync.simdata.line import LineScenario, simulate_line

    sim = simulate_line(LineScenario(seed=3, n_board_views=4, test_motion=False, laps=2, rate_hz=1000.0))
    return write_simulation(sim, tmp_path / "tiny.mcap")[0], sim.truth


def _load_service_load():
    spec = importlib.util.spec_from_file_location("service_load", SERVICE_LOAD)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_service_load_loop_continues_stamps_and_seq(tmp_path):
    """The memory run's looped log stays a valid, continuous stream: seq +1, 1 ms steps, no jump at the seam."""
    import numpy as np
    from eyesync.service.log import read_log

    bench = _load_service_load()
    log, truth = _tiny_line_log(tmp_path)
    records = sorted(read_log(log), key=lambda r: r.log_time_ns)
    duration = (records[-1].log_time_ns - records[0].log_time_ns) * 1e-9
    stream = list(bench.message_stream(records, duration + 10.0, truth["phases"]["line_following"][0]))
    t_rel = np.array([t for _, t, _ in stream])
    assert np.all(np.diff(t_rel) >= -1e-9) and duration + 9.0 < t_rel[-1] <= duration + 10.0
    joints = [json.loads(p) for topic, _, p in stream if topic == "joint_states"]
    seq = np.array([j["seq"] for j in joints])
    stamp = np.array([j["stamp"] for j in joints])
    q = np.array([j["position"] for j in joints])
    assert np.all(np.diff(seq) == 1)
    np.testing.assert_allclose(np.diff(stamp), 1e-3, atol=1e-9)
    n_log = sum(1 for r in records if r.topic == "joint_states")
    step = np.max(np.abs(np.diff(q, axis=0)), axis=1)  # rad per 1-ms sample
    assert np.max(step[n_log - 3:n_log + 2]) < 1e-3  # no jump where the loop closes (the robot is at rest)
    assert np.max(step[n_log - 1:]) <= np.max(step[:n_log - 1])
    lines = [json.loads(p) for topic, _, p in stream if topic == "camera/line"]
    assert np.all(np.diff([d["seq"] for d in lines]) == 1)
    assert len(lines) > 2 * sum(1 for r in records if r.topic == "camera/line")


def test_service_load_end_to_end(tmp_path):
    """One speed against a real ``eyesync serve``: every message arrives, estimates come, SIGTERM exits 0."""
    bench = _load_service_load()
    log, _ = _tiny_line_log(tmp_path)
    out = tmp_path / "service_load.json"
    result = bench.main(["--log", str(log), "--speeds", "4", "--congestion", "block", "--json", str(out),
                         "--workdir", str(tmp_path / "work"), "--drain-timeout", "60", "--stall-timeout", "30"])
    assert json.loads(out.read_text())["meta"]["log"]["counts"]["camera/line"] == 198
    (run,) = result["runs"]
    assert run["exit_code"] == 0 and run["drained"]
    assert run["dropped"]["total"] == 0
    assert run["publisher"]["published"]["camera/line"] == 198
    assert run["estimates_received"] >= 1 and run["lines_never_in_an_estimate"] == 0
    assert run["latency_s"]["n"] == 198 and run["latency_s"]["p50"] > 0
    # A tiny log may be solved by batch solves only: then the service has no per-frame figure to report.
    assert run["update_source"] in ("frame_update_s", "update_s", "none reported")
    assert run["update_source"] == "none reported" or run["update_s"]["n"] >= 1
    assert run["memory"]["start_mb"] > 0 and run["cpu_pct_until_drained"] is not None
    assert {c["check"].split(":")[0] for c in result["checks"]} == {"4x"}


def test_live_fold_benchmark_folds_every_frame(tmp_path):
    """benchmarks/live_fold.py, one pass: every frame folded in both cases, the reference continued on new line."""
    spec = importlib.util.spec_from_file_location("live_fold", BENCHMARK.parent / "live_fold.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    out = bench.main(["--repeats", "1", "--json", str(tmp_path / "fold.json")])
    assert json.loads((tmp_path / "fold.json").read_text())["results"] == out["results"]
    for name, r in out["results"].items():
        assert r["folded"] == r["frames"] > 50, name
        assert 0 < r["fold_ms"]["p50"] <= r["fold_ms"]["p99"] <= r["fold_ms"]["max"], name
    assert out["results"]["new line (from the board solution)"]["frames_that_continued_the_reference"] > 3
    assert "known line, 4 ms asleep before each" in out["results"]  # the service's case (--gap-ms)


def test_a_written_result_names_no_machine_folder(tmp_path):
    """Committed results hold the runs' work folders (temporary), the repository and the data beside it:
    ``provenance.write_json`` writes them as ``$TMPDIR/``, relative, and ``../shared/``."""
    import tempfile

    spec = importlib.util.spec_from_file_location("provenance", BENCHMARK.parent / "provenance.py")
    provenance = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(provenance)
    repo = BENCHMARK.parents[1]
    result = {"log": str(Path(tempfile.gettempdir()) / "soak-x" / "r-0000.mcap"),
              "stdout_tail": f"log {tempfile.gettempdir()}/soak-x; data {repo.parent / 'shared' / 'real'}",
              "script": str(repo / "benchmarks" / "soak.py")}
    out = tmp_path / "deep" / "r.json"
    provenance.write_json(out, result)
    got = json.loads(out.read_text())
    assert got == {"log": "$TMPDIR/soak-x/r-0000.mcap", "stdout_tail": "log $TMPDIR/soak-x; data ../shared/real",
                   "script": "benchmarks/soak.py"}
