"""Real robots, no ground truth: the published Estimate must predict held-out views better than a fit
that trusts the robot's table (benchmarks/held_out.py; figures in benchmarks/real_*.py)."""

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
REAL = Path(__file__).resolve().parents[2] / "shared" / "real"


def _load(name: str):
    if str(BENCH) not in sys.path:
        sys.path.insert(0, str(BENCH))
    spec = importlib.util.spec_from_file_location(name, BENCH / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _heldout_rms(held_out, setup, views, kinematics, folds):
    sq = []
    for test in held_out.folds(len(views), folds, 0):
        train = [v for i, v in enumerate(views) if i not in set(test.tolist())]
        est = held_out.solve(setup, train, kinematics)
        sq += [np.sum((held_out.predict(est, setup, views[i]) - views[i]["corners"]) ** 2, axis=1) for i in test]
    return float(np.sqrt(np.mean(np.concatenate(sq))))


@pytest.mark.skipif(not (REAL / "jaka_zu7_charuco" / "derived" / "views.csv").exists(),
                    reason="shared/real/jaka_zu7_charuco is absent")
def test_jaka_published_estimate_predicts_held_out_views():
    bench, held_out = _load("real_handeye"), _load("held_out")
    setup, views = bench.load_views()
    auto, fixed = (_heldout_rms(held_out, setup, views, k, 3) for k in ("auto", "fixed"))
    assert auto < 1.4 and auto < 0.8 * fixed, (auto, fixed)  # measured 1.25 / 2.31 px with 5 folds
    held = _heldout_rms(held_out, bench.load_views(camera_sigma=None)[0], views, "auto", 3)
    assert auto < 0.95 * held, (auto, held)  # the distortion held at 0: 1.48 px with 5 folds


@pytest.mark.skipif(not (REAL / "jaka_zu7_charuco" / "derived" / "views.csv").exists(),
                    reason="shared/real/jaka_zu7_charuco is absent")
def test_jaka_undistorted_corners_keep_a_lens_distortion_the_data_determine():
    """The data set's "undistorted" pixels: with the distortion free (``CAMERA_SIGMA``), the 45 views
    determine k1 0.08-0.10 and k2 -0.17 to -0.22 at 12-28 sigma, with the DH-held fit as with the fitted robot."""
    bench, held_out = _load("real_handeye"), _load("held_out")
    setup, views = bench.load_views()
    for kinematics in ("auto", "fixed"):
        est = held_out.solve(setup, views, kinematics)
        k, sigma = np.asarray(est["intrinsics"]["dist"]), np.asarray(est["intrinsics"]["sigma"]["dist"])
        assert 0.06 < k[0] < 0.12 and -0.26 < k[1] < -0.13, k
        assert np.all(np.abs(k[:3]) > 10 * sigma[:3]), (k, sigma)
        np.testing.assert_allclose(est["intrinsics"]["K"], setup["camera"]["K"], atol=0.01)  # K held (0.001 px)


@pytest.mark.skipif(not (REAL / "franka_panda_charuco" / "derived_charuco_corners.json").exists()
                    or not (REAL / "inputs" / "franka_setup_urdf.json").exists(),
                    reason="shared/real Franka data are absent")
def test_franka_dh_and_urdf_setups_predict_alike():
    import json

    bench, held_out = _load("real_franka"), _load("held_out")
    views = bench.load_views()
    setups = {k: json.loads(p.read_text()) for k, p in bench.SETUPS.items()}
    dh, urdf = (_heldout_rms(held_out, setups[k], views, "auto", 4) for k in ("dh", "urdf"))
    fixed = _heldout_rms(held_out, setups["dh"], views, "fixed", 4)
    assert dh < 1.2 and urdf < 1.2 and dh < 0.3 * fixed, (dh, urdf, fixed)  # measured 0.73 / 0.68 / 5.6 px
