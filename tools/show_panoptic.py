#!/usr/bin/env python3
"""Show a run's panoptic.ply (instance colours) in an Open3D window, or save a screenshot with --png.

    python tools/show_panoptic.py runs/demo_room [--png out.png]
"""
import argparse
import sys
from pathlib import Path

import numpy as np

from onlinepg_ti.deps import import_open3d
from onlinepg_ti.errors import OnlinePGError


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run")
    ap.add_argument("--png", help="render offscreen to this PNG instead of opening a window")
    args = ap.parse_args()
    try:
        o3d = import_open3d()
    except OnlinePGError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    from plyfile import PlyData

    v = PlyData.read(str(Path(args.run) / "panoptic.ply"))["vertex"].data
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.stack([v["x"], v["y"], v["z"]], 1).astype(float)))
    pcd.colors = o3d.utility.Vector3dVector(np.stack([v["red"], v["green"], v["blue"]], 1) / 255.0)
    if args.png:
        vis = o3d.visualization.Visualizer()
        vis.create_window(visible=False)
        vis.add_geometry(pcd)
        vis.capture_screen_image(args.png, do_render=True)
        vis.destroy_window()
    else:
        o3d.visualization.draw_geometries([pcd])
    return 0


if __name__ == "__main__":
    sys.exit(main())
