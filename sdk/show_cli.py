"""`scatterdet show SCENE_DIR --out sheet.png`: a contact sheet of a scene."""

from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("show", help="draw a contact sheet of a scene directory")
    p.add_argument("scene", help="scene directory (the layout of FORMAT.md)")
    p.add_argument("--out", required=True, help="PNG file to write")
    p.add_argument("--frames", type=int, default=8, help="frames on the sheet (default 8)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from runtime.scene import read_scene
    from sdk.visualize import contact_sheet, save_png

    scene = read_scene(args.scene)
    path = save_png(args.out, contact_sheet(scene, num_frames=args.frames))
    print(f"wrote {path}")
    return 0
