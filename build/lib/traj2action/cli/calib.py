"""``traj2action calib``: camera intrinsics (checkerboard / ChArUco) and AprilTag-board extrinsics."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("calib", help="calibrate cameras (intrinsics, AprilTag-board extrinsics)")
    cmd = p.add_subparsers(dest="calib_command", metavar="SUBCOMMAND", required=True)

    b = cmd.add_parser("board", help="write the default board layout (and a printable image)")
    b.add_argument("--out", type=Path, required=True, help="board layout JSON to write")
    b.add_argument("--tag-mm", type=float, default=70.0)
    b.add_argument("--spacing-mm", type=float, default=21.0)
    b.add_argument("--print", dest="print_png", type=Path, help="also render a printable PNG here")
    b.add_argument("--dpi", type=float, default=300.0)
    b.set_defaults(func=_board)

    i = cmd.add_parser("intrinsics", help="camera matrix and distortion from pattern images")
    i.add_argument("--camera", required=True, help="camera name")
    i.add_argument("--images", type=Path, required=True, help="folder of images of the pattern")
    i.add_argument("--pattern", choices=("checkerboard", "charuco"), default="checkerboard")
    i.add_argument(
        "--rows", type=int, required=True, help="inner corners (checkerboard) or squares (charuco)"
    )
    i.add_argument("--cols", type=int, required=True)
    i.add_argument("--square-mm", type=float, required=True)
    i.add_argument("--marker-mm", type=float, default=0.0, help="ChArUco marker side")
    i.add_argument("--dictionary", default="5x5_100", help="ChArUco marker dictionary")
    i.add_argument("--out", type=Path, required=True, help="intrinsics file; other cameras in it are kept")
    i.set_defaults(func=_intrinsics)

    e = cmd.add_parser(
        "extrinsics", help="every camera's pose in the world from images of the AprilTag board"
    )
    e.add_argument(
        "--images", type=Path, required=True, help="folder with <camera>.png or <camera>/ per camera"
    )
    e.add_argument("--intrinsics", type=Path, required=True, help="file written by 'calib intrinsics'")
    e.add_argument("--board", type=Path, help="board layout JSON (default: the five-tag board)")
    e.add_argument("--out", type=Path, required=True, help="calibration JSON to write")
    e.add_argument("--cameras", nargs="+", help="only these cameras (default: every camera with images)")
    e.add_argument("--refine-tags", action="store_true", help="also refine each tag's in-plane placement")
    e.set_defaults(func=_extrinsics)


def _read_images(paths: list[Path]):
    import cv2

    from traj2action.calib import CalibrationError

    out = []
    for p in paths:
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise CalibrationError(f"{p}: cannot read image")
        out.append(img)
    return out


def _image_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)


def _board(args: argparse.Namespace) -> int:
    from PIL import Image

    from traj2action.calib.board import default_board, render_board, save_board

    board = default_board(args.tag_mm / 1000.0, args.spacing_mm / 1000.0)
    save_board(args.out, board)
    print(f"wrote {args.out}")
    if args.print_png:
        img, _ = render_board(board, px_per_m=args.dpi / 0.0254)
        Image.fromarray(img).save(args.print_png, dpi=(args.dpi, args.dpi))  # the dpi tag keeps print scale
        print(
            f"wrote {args.print_png} ({img.shape[1]}x{img.shape[0]} px at {args.dpi:g} dpi: print at 100 %)"
        )
    return 0


def _intrinsics(args: argparse.Namespace) -> int:
    from traj2action.calib import CalibrationError, load_calibration, save_calibration
    from traj2action.calib.intrinsics import PatternSpec, calibrate_intrinsics

    if not args.images.is_dir():
        raise CalibrationError(f"{args.images}: not a folder of images")
    files = _image_files(args.images)
    spec = PatternSpec(
        kind=args.pattern,
        rows=args.rows,
        cols=args.cols,
        square_m=args.square_mm / 1000.0,
        marker_m=args.marker_mm / 1000.0,
        dictionary=args.dictionary,
    )
    cam, report = calibrate_intrinsics(_read_images(files), spec, args.camera, [f.name for f in files])
    cameras = load_calibration(args.out) if args.out.exists() else {}
    cameras[args.camera] = cam
    save_calibration(args.out, cameras)
    print(json.dumps(report, indent=2))
    print(f"wrote camera {args.camera!r} to {args.out}", file=sys.stderr)
    return 0


def _extrinsics(args: argparse.Namespace) -> int:
    import cv2

    from traj2action.calib import CalibrationError, load_calibration, save_calibration
    from traj2action.calib.board import default_board, load_board
    from traj2action.calib.extrinsics import calibrate_extrinsics, detect_tags, draw_overlay

    board = load_board(args.board) if args.board else default_board()
    intrinsics = load_calibration(args.intrinsics)
    if not args.images.is_dir():
        raise CalibrationError(f"{args.images}: not a folder")
    per_camera: dict[str, list[Path]] = {}
    for p in sorted(args.images.iterdir()):
        if p.is_dir():
            per_camera[p.name] = _image_files(p)
        elif p.suffix.lower() in IMAGE_SUFFIXES:
            per_camera.setdefault(p.stem, []).append(p)
    names = args.cameras or sorted(per_camera)
    missing = [n for n in names if not per_camera.get(n)]
    if missing or not names:
        raise CalibrationError(
            f"{args.images}: no images for cameras {missing or names}; found {sorted(per_camera)}"
        )
    images = {n: _read_images(per_camera[n]) for n in names}
    detections = [detect_tags(images[n], board, n, [p.name for p in per_camera[n]]) for n in names]
    result = calibrate_extrinsics(detections, intrinsics, board, refine_tags=args.refine_tags)
    save_calibration(args.out, result.cameras, extra={"board": board.to_json()})
    report_path = args.out.parent / "calibration_report.json"
    report_path.write_text(json.dumps(result.report, indent=2) + "\n")
    for det in detections:
        overlay = draw_overlay(
            images[det.camera][0], det, result.cameras[det.camera], board, result.tag_offsets
        )
        cv2.imwrite(
            str(args.out.parent / f"overlay_{det.camera}.png"), cv2.cvtColor(overlay, cv2.COLOR_RGB2BGR)
        )
    print(json.dumps(result.report["cameras"], indent=2))
    print(f"wrote {args.out}, {report_path} and overlay_<camera>.png", file=sys.stderr)
    return 0
