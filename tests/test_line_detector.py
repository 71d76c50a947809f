"""The line detector (``clients/vision/lines.py``) on images made to look like a camera's, not a renderer's:
uneven light, a textured table, optics blur, sensor noise, JPEG, something else dark in the view.

No real line images are in the data this project has (``shared/real`` holds boards only), so these
are what a real image adds to the rendered ones the cell tests use, each with its truth.
"""

import cv2
import numpy as np
import pytest

from eyesync.clients.vision.lines import LINE_ROWS, detect_line, line_image_rows, line_message

H, W = 720, 960


def cable_u(v: np.ndarray) -> np.ndarray:
    """The cable's centre column (px) at row ``v``: a gentle curve across the image."""
    return 430.0 + 70.0 * np.sin(v / 260.0) + 0.08 * v


def camera_like_image(rng: np.random.Generator, *, width_px: float = 11.0, depth: float = 70.0,
                      blur_px: float = 1.2, noise: float = 3.0, jpeg: int | None = 85, box_px: int = 0) -> np.ndarray:
    """(H, W) uint8: a dark cable of ``width_px`` on a lit, textured table, area-sampled 8x along the rows."""
    k = 8
    v = np.arange(H, dtype=float)[:, None]
    x = (np.arange(W * k, dtype=float) + 0.5) / k - 0.5  # sub-pixel sample positions, pixel centres at integers
    # Light falling off to the corners (a lens's vignetting and a lamp off to one side), a table's grain.
    r2 = ((x[None, :] - 0.45 * W) / W) ** 2 + ((v - 0.5 * H) / H) ** 2
    light = 205.0 - 90.0 * r2 + 6.0 * np.sin(x[None, :] / 37.0 + v / 53.0) + 4.0 * np.sin(x[None, :] / 11.0 - v / 7.0)
    edge = 0.5 * width_px - np.abs(x[None, :] - cable_u(v))
    cover = np.clip(edge + 0.5, 0.0, 1.0)  # 1 inside, a one-pixel soft edge
    image = light - depth * cover
    if box_px:  # a darker object beside the cable, ``box_px`` wide on the rows 100-260 (a tool, a board's square)
        image[100:260, (800 * k):((800 + box_px) * k)] -= 120.0
    image = image.reshape(H, W, k).mean(axis=2)  # each pixel the average of its area
    image = cv2.GaussianBlur(image, (0, 0), blur_px)
    image = np.clip(image + rng.normal(0.0, noise, image.shape), 0, 255).astype(np.uint8)
    if jpeg is not None:
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, jpeg])
        image = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
    return image


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_camera_like_images_give_the_cable_centre_to_a_fifth_of_a_pixel(seed):
    image = camera_like_image(np.random.default_rng(seed))
    rows = line_image_rows(H, LINE_ROWS)
    uv = detect_line(image, rows)
    assert len(uv) == LINE_ROWS  # every sampled row found it
    err = uv[:, 0] - cable_u(uv[:, 1])
    assert np.sqrt(np.mean(err**2)) < 0.2 and np.abs(err).max() < 0.5, err
    # Curved over the image (2.9 px off the best parabola, 30 px off a straight line): every row is the line's.
    # (one_line had kept only the straight band's rows: 26 of 30 before it refitted its parabola.)
    assert len(line_message(image, 0.0, 0)["points"]) == LINE_ROWS


def test_another_dark_object_in_view_is_left_out_and_the_message_is_the_contracts():
    rows = line_image_rows(H, LINE_ROWS)
    image = camera_like_image(np.random.default_rng(3), box_px=25)
    raw = detect_line(image, rows)
    on_box = (raw[:, 1] >= 100) & (raw[:, 1] < 260) & (np.abs(raw[:, 0] - 812.0) < 20.0)
    assert on_box.sum() >= 5  # the row-wise detector took the darker object on those rows
    message = line_message(cv2.cvtColor(image, cv2.COLOR_GRAY2BGR), 12.5, 7)
    points = np.array(message["points"])
    assert message["stamp"] == 12.5 and message["seq"] == 7
    assert len(points) == LINE_ROWS - on_box.sum()  # those rows left out (one_line), the others kept
    assert np.abs(points[:, 0] - cable_u(points[:, 1])).max() < 0.5
    # Wider than a line may be (40 px): those rows give nothing (the darkest run is the object), the rest do.
    wide = detect_line(camera_like_image(np.random.default_rng(3), box_px=60), rows)
    assert len(wide) == LINE_ROWS - on_box.sum() and np.abs(wide[:, 0] - cable_u(wide[:, 1])).max() < 0.5


def test_an_image_without_a_line_gives_no_message():
    rng = np.random.default_rng(4)
    table = np.clip(180.0 + rng.normal(0.0, 3.0, (H, W)), 0, 255).astype(np.uint8)
    assert line_message(table, 0.0, 0) is None
    faint = camera_like_image(rng, depth=20.0)  # below the 30-grey-level contrast a line must have
    assert line_message(faint, 0.0, 0) is None
