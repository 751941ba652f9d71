"""``--viewer``: a run streamed live into Rerun (the optional ``[viewer]`` extra, ``rerun-sdk``).

Specs: ``rerun`` spawns a viewer on this machine; ``rerun:FILE.rrd`` records to a file (headless machines;
open it later with ``rerun FILE.rrd``); ``rerun+connect:HOST:PORT`` streams to a viewer already running
there (``rerun`` listens on 9876). What is logged, on the ``frame`` timeline (the sequence's frame index):
  - every frame of the sequence up to the run's position: ``world/camera`` (pose and pinhole), its colour
    and depth images, and on keyframes with priors the 2D mask ids (``world/camera/image/masks``);
  - per keyframe, after its optimisation: the Gaussian centres in their colours (``world/gaussians``) and
    those the keyframe inserted (``world/gaussians/new``, drawn larger);
  - per window move: the global map's voxels coloured by their fused instance (``world/panoptic/voxels``),
    each instance's box labelled with the class of its mean feature (``world/panoptic/boxes``), and the
    window's keyframes (``world/window``);
  - at the end, the output layer's panoptic voxels and boxes, as the run writes them;
  - the four stage timings (seconds so far) and the FPS as scalars (``stats/...``).
Logging reads the run's state and writes nothing back, so a run's outputs are the same with or without it.
"""
from __future__ import annotations

import os
import shutil
import socket
import time
from pathlib import Path
from typing import Optional

import numpy as np

from .errors import OnlinePGError

DEFAULT_PORT = 9876
START_TIMEOUT_S = 10.0  # a spawned viewer that does not listen by then did not start (ONLINEPG_VIEWER_TIMEOUT)


def _import_rerun():
    try:
        import rerun as rr
    except ImportError:
        raise OnlinePGError("--viewer rerun needs the viewer extra: pip install 'onlinepg-ti[viewer]' "
                            "(rerun-sdk)") from None
    return rr


def _listening(host: str, port: int, timeout: float) -> bool:
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return True
    except OSError:
        return False


def _host_port(addr: str):
    host, _, port = addr.rpartition(":")
    if not host or not port.isdigit():
        raise OnlinePGError(f"--viewer rerun+connect:{addr}: give HOST:PORT, e.g. rerun+connect:127.0.0.1:9876")
    return host, int(port)


def default_blueprint():
    """The layout a run opens in: the 3D map large, the camera's images and the stage scalars beside it."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="/world", name="map"),
            rrb.Vertical(rrb.Spatial2DView(origin="/world/camera/image", name="camera"),
                         rrb.TimeSeriesView(origin="/stats", name="stages (s) and FPS")),
            column_shares=[3, 2]),
        collapse_panels=True)


def _spawn_viewer() -> None:
    """Start ``rerun`` listening on DEFAULT_PORT, detached (its own session, no inherited output: a pipe the
    run writes to still ends with the run), and wait until it listens; a one-line error otherwise."""
    import subprocess
    import sys

    here = Path(sys.executable).parent / "rerun"  # the viewer the [viewer] extra installs beside python
    exe = shutil.which("rerun") or (str(here) if here.exists() else None)
    if exe is None:
        raise OnlinePGError("--viewer rerun: the `rerun` viewer executable is not on PATH "
                            "(pip install 'onlinepg-ti[viewer]'), or record with --viewer rerun:FILE.rrd")
    proc = subprocess.Popen([exe, f"--port={DEFAULT_PORT}"], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    bound = float(os.environ.get("ONLINEPG_VIEWER_TIMEOUT") or START_TIMEOUT_S)
    t0 = time.monotonic()
    while not _listening("127.0.0.1", DEFAULT_PORT, 0.2):
        code = proc.poll()
        if code is not None or time.monotonic() - t0 > bound:
            if code is None:
                proc.kill()
                proc.wait()
            how = f"exited with code {code}" if code is not None else f"did not start within {bound:.0f} s"
            raise OnlinePGError(f"--viewer rerun: the viewer {how} (no display?): record with "
                                "--viewer rerun:FILE.rrd instead")
        time.sleep(0.1)


class RerunViewer:
    """One recording per run; ``spec`` as in the module docstring."""

    def __init__(self, spec: str, name: str = "onlinepg-ti"):
        rr = self.rr = _import_rerun()
        kind, _, arg = spec.partition(":")
        self.rec = rr.RecordingStream(name)
        if kind == "rerun" and arg:
            path = Path(arg)
            if path.suffix != ".rrd":
                raise OnlinePGError(f"--viewer rerun:{arg}: the recording file must end in .rrd")
            path.parent.mkdir(parents=True, exist_ok=True)
            self.rec.save(str(path))
            self.target = str(path)
        elif kind == "rerun+connect":
            host, port = _host_port(arg)
            if not _listening(host, port, 3.0):
                raise OnlinePGError(f"--viewer {spec}: no Rerun viewer listens at {host}:{port} "
                                    "(start one with `rerun`, or record with --viewer rerun:FILE.rrd)")
            self.rec.connect_grpc(f"rerun+http://{host}:{port}/proxy")
            self.target = f"{host}:{port}"
        elif kind == "rerun":
            if _listening("127.0.0.1", DEFAULT_PORT, 0.5):  # a viewer is up already: use it
                self.rec.connect_grpc(f"rerun+http://127.0.0.1:{DEFAULT_PORT}/proxy")
            else:
                _spawn_viewer()
                self.rec.connect_grpc(f"rerun+http://127.0.0.1:{DEFAULT_PORT}/proxy")
            self.target = "spawned viewer"
        else:
            raise OnlinePGError(f"--viewer {spec!r}: use rerun, rerun:FILE.rrd or rerun+connect:HOST:PORT")
        self.rec.send_blueprint(default_blueprint())
        self.last_frame = -1
        self.seconds = 0.0  # spent logging

    # -- what the run calls ---------------------------------------------------------------------------------
    def _time(self, frame: int) -> None:
        self.rec.set_time("frame", sequence=int(frame))

    def frame(self, frame, masks: Optional[np.ndarray] = None) -> None:
        """A frame read from the sequence: camera, images, and the keyframe's mask ids when given."""
        t0 = time.perf_counter()
        rr, rec = self.rr, self.rec
        self._time(frame.index)
        K = frame.intrinsics
        rec.log("world/camera", rr.Transform3D(translation=frame.pose[:3, 3], mat3x3=frame.pose[:3, :3]))
        rec.log("world/camera/image", rr.Pinhole(image_from_camera=K.matrix(), resolution=[K.width, K.height]))
        # JPEG colour and millimetre depth: a 640x480 frame takes ~0.7 MB instead of 2 MB in the recording
        rec.log("world/camera/image/rgb", rr.Image(frame.rgb).compress(jpeg_quality=90))
        depth_mm = np.clip(np.nan_to_num(frame.depth) * 1000.0 + 0.5, 0, 65535).astype(np.uint16)
        rec.log("world/camera/image/depth", rr.DepthImage(depth_mm, meter=1000.0))
        if masks is not None:
            rec.log("world/camera/image/masks", rr.SegmentationImage(np.asarray(masks, np.int32).astype(np.uint16)))
        self.last_frame = max(self.last_frame, frame.index)
        self.seconds += time.perf_counter() - t0

    def gaussians(self, frame_index: int, means: np.ndarray, colors: np.ndarray, new: np.ndarray) -> None:
        """After a keyframe's optimisation: every Gaussian centre, and the keyframe's new ones."""
        t0 = time.perf_counter()
        rr, rec = self.rr, self.rec
        self._time(frame_index)
        col = (np.clip(colors, 0, 1) * 255).astype(np.uint8)
        rec.log("world/gaussians", rr.Points3D(means, colors=col, radii=0.005))
        rec.log("world/gaussians/new", rr.Points3D(means[new], colors=col[new], radii=0.012))
        self.seconds += time.perf_counter() - t0

    def panoptic(self, frame_index: int, centers: np.ndarray, T: np.ndarray, boxes: list,
                 window_cams: Optional[np.ndarray] = None, window_frames=()) -> None:
        """Voxels coloured by instance, the instances' boxes labelled with their class, the window's cameras."""
        from .io.outputs import instance_colors

        t0 = time.perf_counter()
        rr, rec = self.rr, self.rec
        self._time(frame_index)
        rec.log("world/panoptic/voxels", rr.Points3D(centers, colors=instance_colors(T), radii=0.01))
        if boxes:
            lo = np.array([b["box"][0] for b in boxes], np.float64)
            hi = np.array([b["box"][1] for b in boxes], np.float64)
            ids = np.array([b["id"] for b in boxes], np.int64)
            rec.log("world/panoptic/boxes", rr.Boxes3D(centers=(lo + hi) / 2, half_sizes=(hi - lo) / 2,
                                                       labels=[str(b.get("class_name")) for b in boxes],
                                                       colors=instance_colors(ids)))
        else:
            rec.log("world/panoptic/boxes", rr.Clear(recursive=False))
        if window_cams is not None and len(window_cams):
            rec.log("world/window", rr.Points3D(window_cams, labels=[f"keyframe {f}" for f in window_frames],
                                                colors=[255, 255, 255], radii=0.03))
        self.seconds += time.perf_counter() - t0

    def stats(self, frame_index: int, stages: dict, fps: float) -> None:
        t0 = time.perf_counter()
        rr, rec = self.rr, self.rec
        self._time(frame_index)
        for k in ("preprocess", "optimize", "cluster", "fuse"):
            rec.log(f"stats/{k}_s", rr.Scalars(float(stages.get(k, 0.0))))
        rec.log("stats/fps", rr.Scalars(float(fps)))
        self.seconds += time.perf_counter() - t0

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()


def open_viewer(spec: Optional[str]) -> Optional[RerunViewer]:
    """The viewer for ``--viewer SPEC``, or None."""
    return RerunViewer(spec) if spec else None


def instance_boxes(centers: np.ndarray, voxel_size: float, T: np.ndarray, classes: Optional[np.ndarray],
                   names) -> list:
    """Per instance of T: id, class name (``classes`` per voxel: the argmax class of the instance's voxels,
    by count) and axis-aligned box (``panoptic.output.instance_boxes``: the one instances.json has)."""
    from .panoptic.output import instance_boxes as boxes

    ids, lo, hi = boxes(centers, voxel_size, T)
    if not len(ids):
        return []
    ok = T >= 0
    order = np.argsort(T[ok], kind="stable")
    start = np.searchsorted(T[ok][order], ids)
    end = np.append(start[1:], len(order))
    cl = classes[ok][order] if classes is not None else None
    out = []
    for k, (i, a, b) in enumerate(zip(ids.tolist(), start.tolist(), end.tolist())):
        name = None
        if cl is not None and names:
            v = cl[a:b]
            v = v[v >= 0]
            if len(v):
                name = names[int(np.bincount(v).argmax())]
        out.append({"id": i, "class_name": name, "box": [lo[k].tolist(), hi[k].tolist()]})
    return out
