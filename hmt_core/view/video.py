"""H.264 MP4s that browsers play (yuv420p, faststart), through the ffmpeg binary of imageio-ffmpeg's
wheel; `export_lap` writes one lap with the pilot's recorded steering drawn on the left eye."""
from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from hmt_core.data.laplog import LapReader
from hmt_core.errors import ConfigError, HmtError

try:  # the `train` extra (a car install has no ffmpeg)
    import imageio_ffmpeg
except ModuleNotFoundError:  # pragma: no cover - depends on the install
    imageio_ffmpeg = None


class H264Writer:
    """``write(bgr_frame)`` ... ``release()``: frames of one size to an H.264 MP4 at `fps`."""

    def __init__(self, path, fps: float, size_wh: tuple[int, int]):
        if imageio_ffmpeg is None:
            raise ConfigError("writing MP4 needs imageio-ffmpeg (pip install imageio-ffmpeg, in hmt-core[train])")
        self.path = Path(path)
        self._gen = imageio_ffmpeg.write_frames(
            str(self.path), tuple(int(v) for v in size_wh), fps=float(fps), codec="libx264", pix_fmt_in="bgr24",
            pix_fmt_out="yuv420p", macro_block_size=2, ffmpeg_log_level="error",
            output_params=["-movflags", "+faststart", "-crf", "23"])
        self._gen.send(None)
        self.frames = 0

    def isOpened(self) -> bool:  # noqa: N802 - the cv2.VideoWriter name, so either writer fits
        return self._gen is not None

    def write(self, frame: np.ndarray) -> None:
        self._gen.send(np.ascontiguousarray(frame))
        self.frames += 1

    def release(self) -> None:
        if self._gen is not None:
            self._gen.close()
            self._gen = None


def draw_steering(img: np.ndarray, steering: float, text: str) -> None:
    """A steering bar at the bottom of a BGR frame (centre: straight; ends: +-100) and a line of text."""
    h, w = img.shape[:2]
    y0, x0, x1 = h - 22, 40, w - 40
    cv2.rectangle(img, (0, 0), (w, 26), (0, 0, 0), -1)
    cv2.putText(img, text, (8, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    cv2.rectangle(img, (x0, y0), (x1, y0 + 12), (40, 40, 40), -1)
    cx = (x0 + x1) // 2
    cv2.line(img, (cx, y0 - 3), (cx, y0 + 15), (120, 120, 120), 1)
    px = int(cx + np.clip(steering, -100, 100) / 100 * (x1 - x0) / 2)
    cv2.rectangle(img, (min(cx, px), y0 + 2), (max(cx, px), y0 + 10), (255, 255, 255), -1)
    cv2.putText(img, f"steering {steering:+6.1f}", (x0, y0 - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1,
                cv2.LINE_AA)


def export_lap(lap_path, out, zone_names: dict[int, str] | None = None) -> int:
    """The lap's left eye with its recorded steering drawn, as an H.264 MP4 at the lap's frame rate,
    written to a hidden file beside `out` and renamed onto it when complete. Returns the frames written."""
    out = Path(out)
    if out.suffix.lower() != ".mp4":
        raise ConfigError(f"out must name an .mp4 file, got {out.name!r}", path=out)
    if out.exists() and out.is_dir():
        raise ConfigError("is a folder, not a file (out= names the MP4 to write)", path=out)
    names = zone_names or {}
    with LapReader(lap_path) as lap:
        if len(lap) == 0:
            raise HmtError("the lap has no frames to export", path=lap_path)
        rates = lap.array("frame_rate")
        fps = float(np.median(rates)) if len(rates) and np.median(rates) > 0 else 15.0
        pwm, zones = lap.array("steering_pwm"), lap.array("zone")
        h, w, _ = lap.frame_shape
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(f".{out.stem}.{os.getpid()}.tmp.mp4")
        writer = H264Writer(tmp, fps, (w, h))
        try:
            for i in range(len(lap)):
                img = np.ascontiguousarray(lap[i]["left"][:, :, ::-1])
                steer = float(lap.calibration.to_steering(float(pwm[i])))
                z = int(zones[i])
                draw_steering(img, steer, f"{Path(lap_path).name}  frame {i}  zone {z} {names.get(z, '')}")
                writer.write(img)
            writer.release()
            os.replace(tmp, out)
        except BaseException:
            writer.release()
            tmp.unlink(missing_ok=True)
            raise
        return len(lap)
