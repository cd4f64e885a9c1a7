"""``microneuro calibrate``: camera intrinsics from images of a checkerboard."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tqdm import tqdm

from servo.calibration import BoardSpec, calibrate
from servo.camera.rosyaml import save_camera


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("calibrate", help="calibrate a camera from checkerboard images")
    p.add_argument("images", nargs="+", type=Path, help="board images (PNG, JPEG, ...)")
    p.add_argument("--board", required=True, help="checkerboard:COLSxROWS:SIZEmm (inner corners)")
    p.add_argument("-o", "--output", required=True, type=Path, help="camera_info YAML to write")
    p.add_argument("--name", default="camera", help="camera_name in the file")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    # a progress bar on stderr while the corners are searched (on a terminal only)
    images = tqdm(args.images, desc="calibrate", unit="image", file=sys.stderr, disable=None)
    result = calibrate(images, BoardSpec.parse(args.board), args.name)
    for path, err in result.per_image_px.items():
        print(f"  {path}: {err:.3f} px")
    for s in result.skipped:
        print(f"  skipped: {s}")
    cam = result.camera
    print(
        f"fx = {cam.fx:.2f} px, fy = {cam.fy:.2f} px, c = ({cam.cx:.2f}, {cam.cy:.2f}) px, "
        f"dist = {[round(float(v), 5) for v in cam.dist]}"
    )
    print(
        f"mean reprojection error {result.mean_error_px:.3f} px over "
        f"{len(result.per_image_px)} images (RMS {result.rms_px:.3f} px)"
    )
    save_camera(cam, args.output)
    print(f"written {args.output}")
    return 0
