"""Images in (clients/vision, ``eyesync detect``): OpenCV detection on rendered, warped and real images.

Truth three ways: the PyBullet cell's own board renders (its corners' true
projections), boards drawn by OpenCV and warped through a known homography
(supersampled 4 x 4 and block-averaged, so that edge pixels carry coverage as a
sensor's do), and the real Franka images against their corners derived with
OpenCV's CharucoDetector (shared/real/franka_panda_charuco).
"""

import json
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import zenoh

from eyesync.clients.sim_cell.scene import CellConfig, SimCell
from eyesync.clients.vision.detect import run_detect
from eyesync.clients.vision.sources import folder_frames, open_source
from eyesync.clients.vision.targets import Rejected, TargetDetector, TargetError, TargetSpec
from eyesync.service.log import read_log
from eyesync.service.messages import parse
from eyesync.service.zenoh_io import free_port

EYESYNC = [sys.executable, "-m", "eyesync.clients.cli"]
FRANKA = Path(__file__).resolve().parents[2] / "shared" / "real" / "franka_panda_charuco"
FRANKA_TARGET = {"type": "charuco", "cols": 5, "rows": 7, "square": 0.034, "marker": 0.028,
                 "dictionary": "DICT_6X6_250"}
SIM_TARGET = {"type": "chessboard", "cols": 9, "rows": 7, "square": 0.025}  # the cell's 8 x 6 inner corners
SS = 4  # supersampling of the warped images


def rms(err) -> float:
    return float(np.sqrt(np.mean(np.sum(np.asarray(err) ** 2, axis=1))))


@pytest.fixture(scope="module")
def cell():
    with SimCell(CellConfig()) as c:
        yield c


@pytest.fixture(scope="module")
def sim_views(cell):
    """Three rendered board views and the true pixels of the cell's inner corners."""
    qs = cell.board_views(3, np.random.default_rng(11))
    return [(cell.render(q, line_camera=False), cell.true_corner_pixels(q)) for q in qs]


# --- drawn and warped boards ---------------------------------------------------------------------


def board_picture(spec: TargetSpec, px_per_square: int) -> tuple[np.ndarray, float]:
    """A flat picture of the board, 1 square of white margin, and its scale (px / m)."""
    margin = px_per_square
    size = (spec.cols * px_per_square + 2 * margin, spec.rows * px_per_square + 2 * margin)
    if spec.type == "charuco":
        board = TargetDetector(spec).board
        image = board.generateImage(size, marginSize=margin, borderBits=1)
    elif spec.type == "chessboard":
        image = np.full(size[::-1], 255, np.uint8)
        for b in range(spec.rows):
            for a in range(spec.cols):
                if (a + b) % 2 == 0:  # square (0, 0) black, as CharucoBoard's
                    y, x = margin + b * px_per_square, margin + a * px_per_square
                    image[y:y + px_per_square, x:x + px_per_square] = 0
    else:
        image = np.full(size[::-1], 255, np.uint8)
        for p in spec.object_points():
            centre = margin + (p[:2] / spec.square + 0.5) * px_per_square - 0.5  # cv2's integers: pixel centres
            cv2.circle(image, tuple(int(v) for v in np.rint(centre * 16)), int(0.3 * px_per_square * 16), 0, -1,
                       cv2.LINE_AA, shift=4)
    return image, px_per_square / spec.square


def picture_to_target_origin(spec: TargetSpec, px_per_square: int) -> np.ndarray:
    """The 3x3 map from the target's xy (m) to the picture's pixel centres."""
    s = px_per_square / spec.square
    # The picture's board starts one square (the margin) in; a chessboard's and a grid's frames start one
    # square (chessboard) or half a square (circles) further, at the first inner corner or centre.
    offset = {"charuco": 1.0, "chessboard": 2.0, "circles": 1.5}[spec.type] * px_per_square
    return np.array([[s, 0.0, offset - 0.5], [0.0, s, offset - 0.5], [0.0, 0.0, 1.0]])


def warped_view(spec: TargetSpec, H_image_picture: np.ndarray, size: tuple[int, int], px_per_square: int = 120):
    """The board seen through ``H_image_picture`` (picture px -> image px), and the true pixels of its points."""
    picture, _ = board_picture(spec, px_per_square)
    w, h = size
    # Supersampled: image px (u, v) is supersampled px (SS u + (SS - 1) / 2, ...); block means bring it back.
    S = np.array([[SS, 0.0, 0.5 * (SS - 1)], [0.0, SS, 0.5 * (SS - 1)], [0.0, 0.0, 1.0]])
    big = cv2.warpPerspective(picture, S @ H_image_picture, (w * SS, h * SS), flags=cv2.INTER_LINEAR,
                              borderValue=255)
    image = np.rint(big.reshape(h, SS, w, SS).mean(axis=(1, 3))).astype(np.uint8)
    xy1 = np.column_stack([spec.object_points()[:, :2], np.ones(spec.n_points)])
    uvw = xy1 @ (H_image_picture @ picture_to_target_origin(spec, px_per_square)).T
    return image, uvw[:, :2] / uvw[:, 2:]


def homography(angle_deg: float, scale: float, tilt: tuple[float, float], centre_uv, picture_size) -> np.ndarray:
    """Picture px -> image px: the picture centred, turned, scaled, given a perspective tilt, moved to centre_uv."""
    pw, ph = picture_size
    a = np.radians(angle_deg)
    c, s = np.cos(a), np.sin(a)
    T0 = np.array([[1.0, 0.0, -0.5 * pw], [0.0, 1.0, -0.5 * ph], [0.0, 0.0, 1.0]])
    R = np.array([[scale * c, -scale * s, 0.0], [scale * s, scale * c, 0.0], [0.0, 0.0, 1.0]])
    P = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [tilt[0], tilt[1], 1.0]])
    T1 = np.array([[1.0, 0.0, centre_uv[0]], [0.0, 1.0, centre_uv[1]], [0.0, 0.0, 1.0]])
    return T1 @ P @ R @ T0


def picture_size(spec: TargetSpec, px_per_square: int = 120) -> tuple[int, int]:
    return (spec.cols + 2) * px_per_square, (spec.rows + 2) * px_per_square


WARPS = [(8.0, (2e-4, -1e-4)), (-25.0, (-3e-4, 2e-4)), (172.0, (1e-4, 3e-4))]


# --- (a) rendered and warped images against truth ------------------------------------------------



def into(messages: list):
    """A sink that keeps the messages (their topics dropped)."""
    return lambda topic, message: messages.append(message)

def test_rendered_chessboard_corners_match_truth(sim_views):
    """The cell's 9 x 7 board is symmetric under a half turn: corner 0 is the end nearer the image's top-left."""
    detector = TargetDetector(TargetSpec.from_json(SIM_TARGET))
    errs = []
    for image, truth in sim_views:
        d = detector.detect(image)
        turned = truth[::-1]
        nearer = truth if truth[0].sum() <= turned[0].sum() else turned
        errs.append(d.corners_uv - nearer)
        np.testing.assert_allclose(d.object_points, TargetSpec.from_json(SIM_TARGET).object_points())
    err = np.concatenate(errs)
    print(f"rendered chessboard (SB): corner RMS {rms(err):.3f} px, max {np.abs(err).max():.3f} px")
    # SB measured 0.069 px RMS, 0.26 px max over 20 such views (tests/test_sim_cell.py).
    assert rms(err) < 0.15 and np.abs(err).max() < 0.45
    assert np.all(np.abs(err.mean(axis=0)) < 0.05)


def test_rendered_chessboard_fallback_detector(sim_views):
    """findChessboardCorners + cornerSubPix, SB's fallback, on the same renders."""
    from eyesync.clients.vision.targets import find_chessboard_grid, orient_grid

    errs = []
    for image, truth in sim_views:
        grid = orient_grid(image, find_chessboard_grid(image, (8, 6), method="subpix"), black_origin=False)
        turned = truth[::-1]
        errs.append(grid.reshape(-1, 2) - (truth if truth[0].sum() <= turned[0].sum() else turned))
    assert rms(np.concatenate(errs)) < 0.3


def test_rendered_charuco_corners_match_truth():
    """The cell's ChArUco plate (OpenCV's board image as a texture): ids, board frame and pixels against truth.

    A texture mirrored or turned on the plate would not decode, or would put
    ids where their true projections are not; one shifted or scaled would show
    in the pixel errors. Supersample 4: with 2, CharucoDetector's small
    cornerSubPix window (the markers come within 3 mm of the corners) measured
    0.24 px RMS over these views, 0.14 px with 4 (docs/detect.md).
    """
    with SimCell(CellConfig(board="charuco", supersample=4)) as cell:
        spec = TargetSpec.from_json(cell.target())
        detector = TargetDetector(spec)
        # The cell's target frame is OpenCV's board frame: the same points by id.
        np.testing.assert_allclose(cell.board_object_points(), spec.object_points(), atol=1e-12)
        errs = []
        for q in cell.board_views(3, np.random.default_rng(11)):
            d = detector.detect(cell.render(q, line_camera=False))
            assert len(d.ids) >= 0.75 * spec.n_points
            np.testing.assert_allclose(d.object_points, cell.board_object_points()[d.ids])
            errs.append(d.corners_uv - cell.true_corner_pixels(q)[d.ids])
    err = np.concatenate(errs)
    print(f"rendered ChArUco: {len(err)} corners, RMS {rms(err):.3f} px, max {np.abs(err).max():.3f} px")
    # Issue 12's bar, the chessboard's error on the same cell (0.15 px RMS); 0.142 measured on these 3 views.
    assert rms(err) < 0.15 and np.abs(err).max() < 0.9
    assert np.all(np.abs(err.mean(axis=0)) < 0.05)  # half a pixel or texel off would show here


@pytest.mark.parametrize("warp", WARPS)
def test_warped_charuco_corners_match_homography(warp):
    spec = TargetSpec.from_json(FRANKA_TARGET)
    size = (800, 600)
    H = homography(warp[0], 0.45, warp[1], (400.0, 300.0), picture_size(spec))
    image, truth = warped_view(spec, H, size)
    d = TargetDetector(spec).detect(image)
    assert len(d.ids) >= 20
    err = d.corners_uv - truth[d.ids]
    print(f"warped ChArUco {warp}: {len(d.ids)} corners, RMS {rms(err):.3f} px, max {np.abs(err).max():.3f} px")
    assert rms(err) < 0.3
    assert np.all(np.abs(err.mean(axis=0)) < 0.1)  # the contract's pixel centres: half a pixel off would show
    np.testing.assert_allclose(d.object_points, spec.object_points()[d.ids], atol=1e-7)


@pytest.mark.parametrize("warp", WARPS)
def test_warped_asymmetric_chessboard_starts_at_the_black_square(warp):
    """9 x 6 squares: the colours tell the ends apart, so the order follows the board through any turn."""
    spec = TargetSpec.from_json({"type": "chessboard", "cols": 9, "rows": 6, "square": 0.02})
    H = homography(warp[0], 0.4, warp[1], (400.0, 300.0), picture_size(spec))
    image, truth = warped_view(spec, H, (800, 600))
    d = TargetDetector(spec).detect(image)
    err = d.corners_uv - truth
    assert rms(err) < 0.3, rms(err)


@pytest.mark.parametrize("warp", WARPS[:2])
def test_warped_circle_grid_centres_match_homography(warp):
    spec = TargetSpec.from_json({"type": "circles", "cols": 7, "rows": 5, "square": 0.03})
    H = homography(warp[0], 0.5, warp[1], (400.0, 300.0), picture_size(spec))
    image, truth = warped_view(spec, H, (800, 600))
    d = TargetDetector(spec).detect(image)
    turned = truth[::-1]
    err = d.corners_uv - (truth if truth[0].sum() <= turned[0].sum() else turned)
    print(f"warped circles {warp}: RMS {rms(err):.3f} px")
    # Blob centroids, not the centres' projections: under this mild perspective the bias stays small.
    assert rms(err) < 0.3


# --- (b) the real Franka images ------------------------------------------------------------------


def test_franka_charuco_corners_match_the_derived_ones():
    if not (FRANKA / "derived_charuco_corners.json").is_file():
        pytest.skip(f"real Franka ChArUco images not found at {FRANKA}")
    derived = json.loads((FRANKA / "derived_charuco_corners.json").read_text())["views"]
    spec = TargetSpec.from_json(FRANKA_TARGET)
    detector = TargetDetector(spec)
    diffs, widths = [], []
    for pose, ref in sorted(derived.items()):
        image = cv2.imread(str(FRANKA / "captured-data" / pose / "image.png"), cv2.IMREAD_COLOR)
        d = detector.detect(image)  # the board's axes drawn at its origin: still found
        assert d.ids.tolist() == ref["ids"], pose
        diffs.append(d.corners_uv - np.asarray(ref["corners"]))
        np.testing.assert_allclose(d.object_points, ref["object_points"], atol=1e-7)
        widths.append(d.edge_width_px)
    diff = np.concatenate(diffs)
    print(f"Franka: {len(derived)} views, {len(diff)} corners, max {np.abs(diff).max():.4f} px, "
          f"RMS {rms(diff):.4f} px; "
          f"edge widths {min(widths):.2f}-{max(widths):.2f} px")
    assert np.abs(diff).max() < 0.05
    assert max(widths) < 3.5  # sharp images are far from the blur limit


# --- (c) bad images ------------------------------------------------------------------------------


def test_bad_images_are_counted_and_skipped(tmp_path, sim_views, capsys):
    image, truth = sim_views[0]
    h, w = image.shape
    folder = tmp_path / "images"
    folder.mkdir()
    cv2.imwrite(str(folder / "a_good.png"), image)
    cv2.imwrite(str(folder / "b_blank.png"), np.full_like(image, 200))
    partial = image.copy()
    partial[:, int(truth[:, 0].mean()):] = 200  # the right half of the board covered
    cv2.imwrite(str(folder / "c_partial.png"), partial)
    kernel = np.zeros((9, 9), np.float32)
    kernel[4, :] = 1.0 / 9.0  # a 9 px horizontal motion blur: the board is still found, its edges 4x wider
    cv2.imwrite(str(folder / "d_blurred.png"), cv2.filter2D(image, -1, kernel))
    (folder / "e_notes.png").write_text("not an image")
    cv2.imwrite(str(folder / "f_wrong_size.png"), cv2.resize(image, (2 * w, 2 * h)))
    detector = TargetDetector(TargetSpec.from_json(SIM_TARGET))
    messages = []
    summary = run_detect(folder_frames(folder, period=0.5), detector, [into(messages)], image_size=(w, h),
                         report=sys.stderr)
    assert summary.found == 1 and len(messages) == 1
    assert dict(summary.skipped) == {"no_board": 1, "partial_board": 1, "blurred": 1, "unreadable": 1,
                                     "wrong_size": 1}
    assert messages[0]["stamp"] == 0.0 and messages[0]["seq"] == 0
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 5 and all(line.startswith("skip ") for line in lines)
    assert summary.line() == "6 images: 1 found, 5 skipped (blurred 1, no_board 1, partial_board 1, unreadable 1, " \
                             "wrong_size 1)"


def test_partial_charuco_board_is_below_the_corner_count():
    spec = TargetSpec.from_json(FRANKA_TARGET)
    H = homography(5.0, 0.55, (0.0, 0.0), (400.0, 300.0), picture_size(spec))
    image, truth = warped_view(spec, H, (800, 600))
    image[:, int(np.median(truth[:, 0])) + 5:] = 255  # two of the four corner columns left
    detector = TargetDetector(spec)
    with pytest.raises(Rejected) as rejected:
        detector.detect(image)
    assert rejected.value.reason == "partial_board"
    assert len(TargetDetector(spec, min_corners=4).detect(image).ids) < 12  # found with a lower minimum


def test_target_descriptions_are_validated():
    for bad, field in [({"type": "aruco", "cols": 5, "rows": 7, "square": 0.03}, "target.type"),
                       ({"type": "chessboard", "cols": 1, "rows": 7, "square": 0.03}, "target.cols"),
                       ({"type": "chessboard", "cols": 5, "rows": 7, "square": -1}, "target.square"),
                       ({**FRANKA_TARGET, "marker": 0.05}, "target.marker"),
                       ({"type": "chessboard", "cols": 8, "rows": 8, "square": 0.03}, "quarter turn"),
                       ({**FRANKA_TARGET, "dictionary": "DICT_NONE"}, "target.dictionary")]:
        with pytest.raises(TargetError, match=field):
            TargetSpec.from_json(bad)


# --- (d) the command end to end ------------------------------------------------------------------


def run(args, **kw):
    return subprocess.run(EYESYNC + args, capture_output=True, text=True, timeout=120, **kw)


def test_cli_folder_to_mcap(tmp_path, cell, sim_views):
    folder = tmp_path / "images"
    folder.mkdir()
    for i, (image, _) in enumerate(sim_views):
        cv2.imwrite(str(folder / f"view_{i}.png"), image)
    cv2.imwrite(str(folder / "view_3.png"), np.full_like(sim_views[0][0], 128))
    stamps = tmp_path / "stamps.csv"
    stamps.write_text("filename,stamp\nview_0.png,10.5\nview_1.png,11.25\nview_2.png,12.0\nview_3.png,13.0\n")
    setup = {**cell.setup_message(), "target": SIM_TARGET}
    (tmp_path / "setup.json").write_text(json.dumps({"setup": setup}))
    log = tmp_path / "detections.mcap"
    r = run(["detect", str(folder), "--setup", str(tmp_path / "setup.json"), "--stamps", str(stamps),
             "--out", str(log)])
    assert r.returncode == 0, r.stderr
    assert "skip view_3.png: no_board" in r.stderr
    assert "4 images: 3 found, 1 skipped (no_board 1)" in r.stderr
    records = list(read_log(log))
    assert [rec.topic for rec in records] == ["camera/target"] * 3
    detections = [parse(rec.topic, rec.data) for rec in records]
    assert [d.stamp for d in detections] == [10.5, 11.25, 12.0] and [d.seq for d in detections] == [0, 1, 2]
    for d, (_, truth) in zip(detections, sim_views):
        turned = truth[::-1]
        assert rms(np.asarray(d.corners) - (truth if truth[0].sum() <= turned[0].sum() else turned)) < 0.15


def test_cli_json_lines_and_errors(tmp_path, sim_views):
    folder = tmp_path / "images"
    folder.mkdir()
    cv2.imwrite(str(folder / "only.png"), sim_views[1][0])
    r = run(["detect", str(folder), "--target", json.dumps(SIM_TARGET), "--period", "0.2"])
    assert r.returncode == 0, r.stderr
    (line,) = r.stdout.splitlines()
    message = json.loads(line)
    assert message["seq"] == 0 and len(message["corners"]) == 48 and len(message["object_points"]) == 48
    parse("camera/target", line)

    r = run(["detect", str(folder), "--target", json.dumps({**SIM_TARGET, "type": "dots"})])
    assert r.returncode == 1 and r.stderr.strip().startswith("eyesync detect: target.type must be one of")
    r = run(["detect", str(tmp_path / "missing"), "--target", json.dumps(SIM_TARGET)])
    assert r.returncode == 1 and "not a folder, a video file or a camera index" in r.stderr
    cv2.imwrite(str(folder / "only.png"), np.zeros((50, 50), np.uint8))
    r = run(["detect", str(folder), "--target", json.dumps(SIM_TARGET)])
    assert r.returncode == 1 and "no image gave a detection" in r.stderr and r.stdout == ""


def test_video_frames_are_stamped_by_their_times(tmp_path):
    spec = TargetSpec.from_json(FRANKA_TARGET)
    path = tmp_path / "board.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (800, 600))
    assert writer.isOpened()
    for angle in (0.0, 10.0, 20.0, 30.0):
        image, _ = warped_view(spec, homography(angle, 0.55, (1e-4, 0.0), (400.0, 300.0), picture_size(spec)),
                               (800, 600))
        writer.write(cv2.cvtColor(image, cv2.COLOR_GRAY2BGR))
    writer.release()
    messages = []
    summary = run_detect(open_source(str(path)), TargetDetector(spec), [into(messages)], report=None)
    assert summary.found == 4
    np.testing.assert_allclose([m["stamp"] for m in messages], [0.0, 0.1, 0.2, 0.3], atol=1e-6)


def test_cli_publishes_on_zenoh(tmp_path, sim_views):
    """``--publish``: each detection on eyesync/<robot>/camera/target, seq as in the log."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    folder = tmp_path / "images"
    folder.mkdir()
    for i, (image, _) in enumerate(sim_views):
        cv2.imwrite(str(folder / f"view_{i}.png"), image)
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    received = []
    with zenoh.open(conf) as session:
        sub = session.declare_subscriber("eyesync/cellA/camera/target", lambda s: received.append(
            (str(s.key_expr), json.loads(s.payload.to_bytes()))))
        token = session.liveliness().declare_token("eyesync/cellA/alive")  # what --wait waits for
        r = run(["detect", str(folder), "--target", json.dumps(SIM_TARGET), "--publish", "cellA",
                 "--connect", endpoint, "--wait", "20", "--out", str(tmp_path / "log.mcap")])
        assert r.returncode == 0, r.stderr
        for _ in range(100):
            if len(received) == 3:
                break
            time.sleep(0.05)
        token.undeclare()
        sub.undeclare()
    assert [k for k, _ in received] == ["eyesync/cellA/camera/target"] * 3
    assert [m["seq"] for _, m in received] == [0, 1, 2]
    logged = [json.loads(rec.data) for rec in read_log(tmp_path / "log.mcap")]
    assert [m["corners"] for _, m in received] == [m["corners"] for m in logged]  # what is put is what is logged


def test_stamps_file_and_an_interrupted_run(tmp_path, sim_views):
    """A file the stamps CSV does not list is skipped (no_stamp); Ctrl-C ends a run with what it found."""
    folder = tmp_path / "images"
    folder.mkdir()
    for i, (image, _) in enumerate(sim_views):
        cv2.imwrite(str(folder / f"view_{i}.png"), image)
    stamps = folder / "stamps.csv"  # inside the folder: not taken for an image
    stamps.write_text("view_0.png,1.0\nview_2.png,3.0\n")
    detector = TargetDetector(TargetSpec.from_json(SIM_TARGET))
    messages = []
    summary = run_detect(folder_frames(folder, stamps=stamps), detector, [into(messages)], report=None)
    assert summary.line() == "3 images: 2 found, 1 skipped (no_stamp 1)"
    assert [m["stamp"] for m in messages] == [1.0, 3.0] and [m["seq"] for m in messages] == [0, 1]

    stamps.unlink()  # without --stamps, it would be a file to read (and an unreadable image)

    def interrupted_after_two():
        frames = folder_frames(folder, period=0.1)
        yield next(frames)
        yield next(frames)
        raise KeyboardInterrupt

    summary = run_detect(interrupted_after_two(), detector, [], report=None)
    assert summary.found == 2 and summary.interrupted and summary.line().endswith("; interrupted")
