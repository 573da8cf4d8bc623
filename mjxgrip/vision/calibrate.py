"""Checkerboard calibration on OpenCV: intrinsics from several views, the camera's pose over the
table from the first view.

Convention: the FIRST image shows the board lying on the table where the table frame is wanted:
origin at the centre of the inner-corner grid, x along the board's rows of corners (the
direction with `board_cols` corners), z up. Further images (the board moved or tilted) only
improve the intrinsics. Corners are ordered so that the grid's +x points along the image's +u
and its +y along the image's -v as closely as possible, which removes OpenCV's 180-degree
ordering ambiguity for a camera looking down with |yaw| < 90 deg. The pattern must be
asymmetric (board_cols != board_rows) for the ordering to be unique. No lens distortion is
estimated (the camera model has none).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from mjxgrip.vision.camera import camera_to_spec_keys

__all__ = ["find_board", "board_points", "calibrate_from_images", "calibrate_cli"]


def board_points(board_cols: int, board_rows: int, square_mm: float) -> np.ndarray:
    """(rows * cols, 3) float32 corner positions in metres in the table frame, OpenCV order
    (row by row, j = 0 first): corner (i, j) at x = (i - (cols-1)/2) s, y = -(j - (rows-1)/2) s."""
    s = square_mm * 1e-3
    j, i = np.mgrid[0:board_rows, 0:board_cols]
    x = (i - 0.5 * (board_cols - 1)) * s
    y = -(j - 0.5 * (board_rows - 1)) * s
    return np.stack([x, y, np.zeros_like(x)], -1).reshape(-1, 3).astype(np.float32)


def _load_gray(path) -> np.ndarray:
    import cv2  # optional dependency

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"calibration image not found: {str(path)!r}")
    img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
    if img is None or img.size == 0:
        raise ValueError(f"calibration image {str(path)!r} is not a readable image")
    return img


def find_board(img: np.ndarray, board_cols: int, board_rows: int) -> np.ndarray | None:
    """Sub-pixel inner corners (rows * cols, 2) of a uint8 image, in our order, or None."""
    import cv2  # optional dependency

    ok, corners = cv2.findChessboardCorners(
        img, (board_cols, board_rows), cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    )
    if not ok:
        return None
    corners = cv2.cornerSubPix(
        img,
        corners,
        (5, 5),
        (-1, -1),
        (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4),
    ).reshape(-1, 2)
    # grid +x (along a row) should point along +u, grid -y (down the rows) along +v
    g = corners.reshape(board_rows, board_cols, 2)
    along_row = g[:, -1].mean(0) - g[:, 0].mean(0)
    down_rows = g[-1].mean(0) - g[0].mean(0)
    if along_row[0] + down_rows[1] < 0:
        corners = corners[::-1].copy()
    return corners.astype(np.float32)


def calibrate_from_images(
    paths: Sequence[str | Path], *, board_cols: int, board_rows: int, square_mm: float
) -> dict:
    """Calibrate the camera from checkerboard photos.

    Args:
      paths: image files; the first shows the board in the table frame (module docstring).
      board_cols, board_rows: inner corners per row and per column (OpenCV's pattern size).
      square_mm: the side of one square in mm.

    Returns:
      The [vision] camera keys (image_width_px, image_height_px, fx_px, fy_px, cx_px, cy_px,
      camera_x_mm, camera_y_mm, camera_height_mm, camera_tilt_x_deg, camera_tilt_y_deg,
      camera_yaw_deg) plus "rms_reprojection_px" and "num_images".

    Raises:
      ValueError: bad board settings, images of different sizes, or the board not found in the
        first image / in fewer than one image.
    """
    import cv2  # optional dependency

    if board_cols < 3 or board_rows < 3:
        raise ValueError(f"board_cols = {board_cols}, board_rows = {board_rows}: need >= 3 each")
    if board_cols == board_rows:
        raise ValueError(
            f"board_cols = board_rows = {board_cols}: use an asymmetric board (different inner-"
            "corner counts) so that its orientation, hence the table frame, is unique"
        )
    if not (square_mm > 0 and math.isfinite(square_mm)):
        raise ValueError(f"square_mm = {square_mm!r} must be a positive length")
    if len(paths) == 0:
        raise ValueError("calibrate: no images given")
    obj = board_points(board_cols, board_rows, square_mm)
    size = None
    img_pts, obj_pts, used = [], [], []
    for i, p in enumerate(paths):
        img = _load_gray(p)
        if size is None:
            size = img.shape[::-1]
        elif img.shape[::-1] != size:
            raise ValueError(f"image {str(p)!r} is {img.shape[::-1]}, the first is {size}")
        corners = find_board(img, board_cols, board_rows)
        if corners is None:
            if i == 0:
                raise ValueError(
                    f"no {board_cols}x{board_rows} inner-corner checkerboard found in the first "
                    f"image {str(p)!r} (it defines the table frame)"
                )
            continue
        img_pts.append(corners.reshape(-1, 1, 2))
        obj_pts.append(obj.reshape(-1, 1, 3))
        used.append(str(p))
    flags = cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3
    if len(img_pts) < 3:
        # too few views for a stable principal point: keep it at the image centre
        flags |= cv2.CALIB_FIX_PRINCIPAL_POINT
    w, h = size
    k0 = np.array([[max(w, h), 0, (w - 1) / 2], [0, max(w, h), (h - 1) / 2], [0, 0, 1]], float)
    rms, k, dist, _, _ = cv2.calibrateCamera(
        obj_pts, img_pts, size, k0, np.zeros(5), flags=flags | cv2.CALIB_USE_INTRINSIC_GUESS
    )
    ok, rvec, tvec = cv2.solvePnP(
        obj_pts[0], img_pts[0], k, np.zeros(5), flags=cv2.SOLVEPNP_ITERATIVE
    )
    if not ok:
        raise ValueError("solvePnP failed on the first image")
    r, _ = cv2.Rodrigues(rvec)
    keys = camera_to_spec_keys(k, r, tvec.reshape(3), w, h)
    keys["rms_reprojection_px"] = float(rms)
    keys["num_images"] = len(used)
    return keys


_TOML_KEYS = (
    "image_width_px",
    "image_height_px",
    "fx_px",
    "fy_px",
    "cx_px",
    "cy_px",
    "camera_x_mm",
    "camera_y_mm",
    "camera_height_mm",
    "camera_tilt_x_deg",
    "camera_tilt_y_deg",
    "camera_yaw_deg",
)


def calibrate_cli(
    paths: Sequence[str | Path],
    *,
    board_cols: int,
    board_rows: int,
    square_mm: float,
    out_path: str | Path,
) -> dict:
    """`mjxgrip calibrate IMAGES...`: calibrate and write a TOML with the [vision] camera keys.

    Returns:
      The keys written (plus rms_reprojection_px and num_images, which go in a comment).
    """
    keys = calibrate_from_images(
        paths, board_cols=board_cols, board_rows=board_rows, square_mm=square_mm
    )
    lines = [
        "# Camera calibrated by `mjxgrip calibrate` from "
        f"{keys['num_images']} checkerboard image(s); RMS reprojection error "
        f"{keys['rms_reprojection_px']:.3f} px.",
        f"# Board: {board_cols}x{board_rows} inner corners, {square_mm:g} mm squares; the first "
        "image defines the table frame.",
        "[vision]",
    ]
    for name in _TOML_KEYS:
        v = keys[name]
        lines.append(f"{name} = {v}" if isinstance(v, int) else f"{name} = {v:.6f}")
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + "\n")
    return keys
