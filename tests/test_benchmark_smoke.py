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
