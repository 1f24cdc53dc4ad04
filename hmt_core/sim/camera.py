"""The simulated ZED: two pinhole cameras (12 cm apart) on the car, rendering the cone track with OpenCV.

Geometry (``conf/sim/camera/zed.yaml``): 672x376 per eye, horizontal field of view ``hfov_deg``,
square pixels, principal point at the image centre, mounted ``mount_x`` ahead of the rear axle at
``mount_height`` above the floor, pitched down by ``pitch_deg``; the left eye sits ``baseline / 2`` to
the left of the car's axis, the right eye as far to the right. Frames are RGB uint8 (the lap log's
channel order).

What is drawn, per eye: a sky/wall gradient above the horizon, the floor below it (a plain gradient,
or with domain randomization a world-fixed floor texture warped through the floor's homography), and
every cone in view, near and far, from any part of the track (the paper's Zone 3 confusion comes from
exactly that), as a two-tone cone with its base plate, its size from perspective, drawn far to near so
nearer cones hide farther ones. Projection is vectorized over all cones; cones behind the camera,
beyond ``max_distance`` or outside the field of view are culled before anything is drawn.

Domain randomization (``randomize=True``, all seeded): a brightness gain and a small mount pitch error
per episode (lap), a fixed per-cone shade jitter, a floor texture, and per-frame sensor noise. The
same seed, episode and frame key always give the same pixels.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from hmt_core.errors import ConfigError
from . import configs
from .track import Track
from .vehicle import CarState

CAMERA_KEYS = {"name", "description", "width", "height", "hfov_deg", "baseline", "mount_x", "mount_height",
               "pitch_deg", "frame_rate", "max_distance", "near", "floor_rgb", "floor_far_rgb", "sky_rgb",
               "sky_top_rgb", "antialias", "randomize"}
# Limits of a camera file (one ConfigError line naming the file, the key and the value): every number
# finite; (low, high) with low 0 meaning "> 0".
FRAME_RATE_RANGE = (1.0, 120.0)  # Hz: the ZED runs 15..100 fps; below 1 Hz a frame is a metre of driving
MAX_PIXELS = 4096  # width, height
CAMERA_RANGES = {"baseline": (0, 1.0), "mount_height": (0, 5.0), "max_distance": (0, 1000.0), "near": (0, 10.0),
                 "hfov_deg": (0, 180.0), "mount_x": (-5.0, 5.0), "pitch_deg": (-80.0, 80.0)}
RANDOMIZE_RANGES = {"brightness": (0.0, 0.9), "cone_jitter": (0.0, 255.0), "noise_sigma": (0.0, 64.0),
                    "floor_texture": (0.0, 255.0), "horizon_jitter_deg": (0.0, 10.0)}
_SHIFT = 4  # fixed-point bits for sub-pixel polygon vertices
_ONE = 1 << _SHIFT


@dataclass
class CameraModel:
    name: str = "zed"
    width: int = 672
    height: int = 376
    hfov_deg: float = 90.0
    baseline: float = 0.12
    mount_x: float = 0.40
    mount_height: float = 0.30
    pitch_deg: float = 12.0
    frame_rate: float = 15.0
    max_distance: float = 25.0
    near: float = 0.12
    floor_rgb: tuple = (128, 124, 118)
    floor_far_rgb: tuple = (150, 147, 142)
    sky_rgb: tuple = (196, 202, 210)
    sky_top_rgb: tuple = (170, 178, 190)
    antialias: bool = True
    randomize: dict = field(default_factory=lambda: {"brightness": 0.25, "cone_jitter": 18, "noise_sigma": 4.0,
                                                     "floor_texture": 14, "horizon_jitter_deg": 0.6})
    source: str = "<camera>"

    @classmethod
    def load(cls, spec="zed") -> CameraModel:
        """From a bundled name (``conf/sim/camera/<name>.yaml``), a YAML path, or a mapping."""
        d, src = configs.load("camera", spec)
        unknown = set(d) - CAMERA_KEYS
        if unknown:
            raise ConfigError(f"unknown camera key(s) {sorted(unknown)} (allowed: {sorted(CAMERA_KEYS)})", path=src)
        kw = {k: d[k] for k in d if k in CAMERA_KEYS and k not in ("description",)}
        for k, (lo, hi) in CAMERA_RANGES.items():
            if k in d:
                kw[k] = configs.number(d, k, src, positive=lo == 0, low=lo or None, high=hi)
        if "frame_rate" in d:
            kw["frame_rate"] = check_frame_rate(d["frame_rate"], src)
        for k in ("width", "height"):
            if k in d and not (isinstance(d[k], int) and not isinstance(d[k], bool) and 16 <= d[k] <= MAX_PIXELS):
                raise ConfigError(f"{k!r} must be an integer between 16 and {MAX_PIXELS}, got {d[k]!r}", path=src)
        if not 10 < kw.get("hfov_deg", 90.0) < 170:
            raise ConfigError(f"'hfov_deg' must be between 10 and 170, got {kw['hfov_deg']}", path=src)
        if kw.get("near", cls.near) >= kw.get("max_distance", cls.max_distance):
            raise ConfigError(f"'near' {kw.get('near', cls.near):g} m must be less than 'max_distance' "
                              f"{kw.get('max_distance', cls.max_distance):g} m", path=src)
        for k in ("floor_rgb", "floor_far_rgb", "sky_rgb", "sky_top_rgb"):
            if k in d:
                v = d[k]
                if not (isinstance(v, (list, tuple)) and len(v) == 3 and all(
                        not isinstance(c, bool) and isinstance(c, (int, float)) and 0 <= c <= 255 for c in v)):
                    raise ConfigError(f"{k!r} must be an RGB triple in 0..255, got {v!r}", path=src)
                kw[k] = tuple(v)
        rnd_in = d.get("randomize") or {}
        if not isinstance(rnd_in, dict):
            raise ConfigError(f"'randomize' must be a mapping of {sorted(RANDOMIZE_RANGES)}, got {rnd_in!r}", path=src)
        unknown = set(rnd_in) - set(RANDOMIZE_RANGES)
        if unknown:
            raise ConfigError(f"unknown randomize key(s) {sorted(unknown)} (allowed: {sorted(RANDOMIZE_RANGES)})",
                              path=src)
        rnd = dict(cls().randomize)
        for k, v in rnd_in.items():
            lo, hi = RANDOMIZE_RANGES[k]
            rnd[k] = configs.check_number(v, k, src, positive=False, low=lo, high=hi, where="randomize: ")
        kw["randomize"] = rnd
        return cls(**kw, source=src)

    @property
    def fx(self) -> float:
        return (self.width / 2) / math.tan(math.radians(self.hfov_deg) / 2)

    @property
    def shape(self) -> tuple[int, int, int]:
        return (self.height, self.width, 3)


def check_frame_rate(value, source: str | None = None, key: str = "frame_rate") -> float:
    """A frame rate (Hz) as a float, or one ConfigError line naming `source` and `key`: a finite number
    within `FRAME_RATE_RANGE`. The simulator's own guard (`World.step`) refuses the matching frame period."""
    lo, hi = FRAME_RATE_RANGE
    return configs.check_number(value, key, source, low=lo, high=hi, unit="Hz")


def _gradient(rows: int, width: int, top, bottom) -> np.ndarray:
    t = np.linspace(0.0, 1.0, max(rows, 1))[:, None]
    col = (1 - t) * np.asarray(top, np.float64) + t * np.asarray(bottom, np.float64)
    return np.repeat(col[:, None, :], width, axis=1).astype(np.uint8)[:rows]


class StereoRenderer:
    """Renders left/right frames of one track from a car state (the simulator's hot path)."""

    def __init__(self, camera: CameraModel, track: Track, seed: int = 0, randomize: bool = False):
        self.cam = camera
        self.track = track
        self.seed = int(seed)
        self.randomize = bool(randomize)
        self.rnd = camera.randomize if randomize else {}
        rng = np.random.default_rng([self.seed, 7001])
        base = track.cone_colors[track.cone_shade].astype(np.float64)  # (M, 3)
        if self.randomize and self.rnd.get("cone_jitter", 0):
            base = base + rng.uniform(-1, 1, size=base.shape) * float(self.rnd["cone_jitter"])
        self.cone_rgb = np.clip(base, 0, 255)
        self.cone_dark = np.clip(self.cone_rgb * 0.72, 0, 255)
        self.cone_plate = np.clip(self.cone_rgb * 0.55, 0, 255)
        self.floor_tex = None
        if self.randomize and self.rnd.get("floor_texture", 0):
            self._make_floor_texture(rng, float(self.rnd["floor_texture"]))
        self.noise = None
        sigma = float(self.rnd.get("noise_sigma", 0)) if self.randomize else 0.0
        if sigma > 0:
            n = rng.normal(0, sigma, size=(8, *camera.shape))
            self.noise = (np.clip(n, 0, 255).astype(np.uint8), np.clip(-n, 0, 255).astype(np.uint8))
        self.line = cv2.LINE_AA if camera.antialias else cv2.LINE_8
        self._episode = None
        self.set_episode(0)

    # --- per-episode state (lap): brightness, mount pitch error, background ------------------------
    def set_episode(self, episode: int) -> None:
        if episode == self._episode:
            return
        self._episode = episode
        rng = np.random.default_rng([self.seed, 7002, int(episode)])
        b = float(self.rnd.get("brightness", 0)) if self.randomize else 0.0
        self.gain = float(rng.uniform(1 - b, 1 + b)) if b else 1.0
        pj = float(self.rnd.get("horizon_jitter_deg", 0)) if self.randomize else 0.0
        self.pitch = math.radians(self.cam.pitch_deg + (rng.uniform(-pj, pj) if pj else 0.0))
        c = self.cam
        f = c.fx
        self.horizon = c.height / 2 - f * math.tan(self.pitch)  # image row of the horizon
        hz = int(np.clip(math.ceil(self.horizon), 0, c.height))
        bg = np.empty(c.shape, np.uint8)
        bg[:hz] = _gradient(hz, c.width, c.sky_top_rgb, c.sky_rgb)
        bg[hz:] = _gradient(c.height - hz, c.width, c.floor_far_rgb, c.floor_rgb)
        self.background = bg
        self.floor_row = hz
        # distance haze of the textured floor towards the horizon: weight of the plain far colour per row
        rows = np.arange(hz, c.height) + 0.5
        depth = c.mount_height / np.maximum(np.tan(self.pitch + np.arctan((rows - c.height / 2) / f)), 1e-3)
        haze = np.clip((depth - 3.0) / 12.0, 0, 0.85).astype(np.float32)
        self.haze_rows = int(np.count_nonzero(haze > 0))  # rows are ordered far -> near
        hz_map = np.repeat(haze[: self.haze_rows, None], c.width, axis=1)
        self.haze_w = (np.ascontiguousarray(1 - hz_map), np.ascontiguousarray(hz_map))

    def _make_floor_texture(self, rng, amp: float) -> None:
        x0, y0, x1, y1 = self.track.bounds(margin=self.cam.max_distance * 0.5)
        res = 0.05  # m per texel
        w, h = int((x1 - x0) / res) + 1, int((y1 - y0) / res) + 1
        scale = max(1, int(max(w, h) / 1024) + 1)  # keep the texture <= ~1k texels a side
        res *= scale
        w, h = int((x1 - x0) / res) + 1, int((y1 - y0) / res) + 1
        tex = np.zeros((h, w), np.float32)
        for cells, weight in ((6, 1.0), (24, 0.6), (96, 0.35)):  # blotches of a few metres down to ~20 cm
            small = rng.normal(0, 1, size=(max(2, h * cells // max(w, h)), cells)).astype(np.float32)
            tex += weight * cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
        tex = tex / (np.abs(tex).max() + 1e-6) * amp
        floor = np.asarray(self.cam.floor_rgb, np.float32)[None, None, :] + tex[:, :, None]
        self.floor_tex = np.clip(floor, 0, 255).astype(np.uint8)
        # texel (u, v) -> world (x0 + u*res, y0 + v*res)
        self.tex_to_world = np.array([[res, 0, x0], [0, res, y0], [0, 0, 1]], np.float64)

    # --- geometry ------------------------------------------------------------------------------
    def _eye(self, st: CarState, side: float):
        """World position of an eye and the world->camera rotation rows (right, down, forward)."""
        c = self.cam
        ch, sh = math.cos(st.heading), math.sin(st.heading)
        lat = side * c.baseline / 2  # + = left
        pos = np.array([st.x + c.mount_x * ch - lat * sh, st.y + c.mount_x * sh + lat * ch, c.mount_height])
        cp, sp = math.cos(self.pitch), math.sin(self.pitch)
        fwd = np.array([ch * cp, sh * cp, -sp])
        down = np.array([-ch * sp, -sh * sp, -cp])
        right = np.array([sh, -ch, 0.0])
        return pos, np.stack([right, down, fwd])

    def project(self, st: CarState, points: np.ndarray, side: float = 1.0) -> np.ndarray:
        """World points (N, 3) -> (N, 3) image u, v and depth for one eye (side +1 left, -1 right)."""
        pos, rot = self._eye(st, side)
        pc = (np.asarray(points, np.float64) - pos) @ rot.T
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.cam.width / 2 + self.cam.fx * pc[:, 0] / z
            v = self.cam.height / 2 + self.cam.fx * pc[:, 1] / z
        return np.stack([u, v, z], axis=1)

    # --- drawing -------------------------------------------------------------------------------
    def _floor(self, img: np.ndarray, st: CarState, side: float) -> None:
        if self.floor_tex is None:
            return
        c = self.cam
        pos, rot = self._eye(st, side)
        k = np.array([[c.fx, 0, c.width / 2], [0, c.fx, c.height / 2], [0, 0, 1]])
        hmg = k @ np.stack([rot[:, 0], rot[:, 1], -rot @ pos], axis=1)  # world floor (x, y, 1) -> pixel
        r0 = self.floor_row
        shift = np.array([[1, 0, 0], [0, 1, -r0], [0, 0, 1]], np.float64)
        m = shift @ hmg @ self.tex_to_world
        band = img[r0:]
        warped = cv2.warpPerspective(self.floor_tex, m, (c.width, c.height - r0), flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_CONSTANT, borderValue=tuple(int(v) for v in c.floor_rgb))
        k = self.haze_rows  # rows nearer than that carry no haze
        if k:
            band[:k] = cv2.blendLinear(warped[:k], band[:k], self.haze_w[0], self.haze_w[1])
        band[k:] = warped[k:]

    def _cones(self, img: np.ndarray, st: CarState, cones: np.ndarray, side: float) -> None:
        c = self.cam
        n = len(cones)
        if n == 0:
            return
        pos, rot = self._eye(st, side)
        base = np.concatenate([cones, np.zeros((n, 1))], axis=1) - pos
        pc = base @ rot.T  # base centres in camera coords
        z = pc[:, 2]
        f = c.fx
        keep = (z > c.near) & (z < c.max_distance)
        half_w = math.tan(math.radians(c.hfov_deg) / 2)
        r = self.track.cone_radius
        keep &= np.abs(pc[:, 0]) < z * half_w + 2 * r
        if not np.any(keep):
            return
        idx = np.flatnonzero(keep)
        pcb = pc[idx]
        # world up (0, 0, 1) in camera coords is rot[:, 2]; apex = base + h * up
        apex = pcb + self.track.cone_height * rot[:, 2]
        zb, za = pcb[:, 2], np.maximum(apex[:, 2], c.near)
        ub = c.width / 2 + f * pcb[:, 0] / zb
        vb = c.height / 2 + f * pcb[:, 1] / zb
        ua = c.width / 2 + f * apex[:, 0] / za
        va = c.height / 2 + f * apex[:, 1] / za
        w = f * r / zb
        onscreen = (ub + w > -2) & (ub - w < c.width + 2) & (np.minimum(va, vb) < c.height + 2) & (vb > -2)
        order = np.argsort(-zb[onscreen], kind="stable")
        sel = np.flatnonzero(onscreen)[order]
        pts = np.stack([ua, va, ub - w, vb, ub, vb + 0.25 * w, ub + w, vb], axis=1)[sel]
        pts = np.rint(np.clip(pts, -1e5, 1e5) * _ONE).astype(np.int32)
        plate_h = np.maximum(0.22 * w[sel], 0.6)
        plate = np.rint(np.stack([ub[sel] - 1.25 * w[sel], vb[sel] - plate_h, ub[sel] + 1.25 * w[sel],
                                  vb[sel] + 0.35 * plate_h], axis=1).clip(-1e5, 1e5) * _ONE).astype(np.int32)
        ids = idx[sel]
        light, dark, pl = self.cone_rgb[ids], self.cone_dark[ids], self.cone_plate[ids]
        fill = cv2.fillConvexPoly
        line = self.line
        for j in range(len(sel)):
            p = pts[j]
            x0, y0, x1, y1 = plate[j]
            fill(img, np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], np.int32), pl[j].tolist(), line, _SHIFT)
            fill(img, np.array([[p[0], p[1]], [p[2], p[3]], [p[4], p[5]]], np.int32), light[j].tolist(), line, _SHIFT)
            fill(img, np.array([[p[0], p[1]], [p[4], p[5]], [p[6], p[7]]], np.int32), dark[j].tolist(), line, _SHIFT)

    def render_eye(self, st: CarState, cones: np.ndarray | None = None, side: float = 1.0, key: int = 0) -> np.ndarray:
        img = self.background.copy()
        self._floor(img, st, side)
        self._cones(img, st, self.track.cones if cones is None else cones, side)
        if self.gain != 1.0:
            img = cv2.convertScaleAbs(img, alpha=self.gain)
        if self.noise is not None:
            i = int(np.random.default_rng([self.seed, 7003, int(key), int(side > 0)]).integers(len(self.noise[0])))
            cv2.add(img, self.noise[0][i], dst=img)
            cv2.subtract(img, self.noise[1][i], dst=img)
        return img

    def render(self, st: CarState, cones: np.ndarray | None = None, key: int = 0,
               episode: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(left, right) RGB uint8 frames (H, W, 3) of the car state; `cones` overrides their positions
        (moved cones), `key` picks the frame's sensor noise, `episode` the per-lap randomization."""
        if episode is not None:
            self.set_episode(episode)
        return self.render_eye(st, cones, +1.0, key), self.render_eye(st, cones, -1.0, key)
