"""What the lap browser reads: the laps of a folder, one lap's series and frames, and the zone spec.

Lap logs are only opened read-only (`LapReader`); the only file this module writes is the zone spec
(`save_zone_spec`), through a hidden temporary file in the same folder and `os.replace`, so a reader
(the editor) never sees half a spec.
"""
from __future__ import annotations

import contextlib
import os
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml

from hmt_core.data.editor import ZONES_FORMAT, ZONES_VERSION, ZoneSpec, find_laps
from hmt_core.data.laplog import LapReader, check_and_repair
from hmt_core.errors import ConfigError, HmtError, LapLogError
from hmt_core.tasks import get_tasks

try:  # colours like the report's plots; a car install has no matplotlib
    from matplotlib.colors import to_hex
except ModuleNotFoundError:  # pragma: no cover - matplotlib is in every install that runs the viewer
    to_hex = None

ZONE_SPEC_NAME = "zones.yaml"
_TAB10 = {"tab:blue": "#1f77b4", "tab:orange": "#ff7f0e", "tab:green": "#2ca02c", "tab:red": "#d62728",
          "tab:purple": "#9467bd", "tab:brown": "#8c564b", "tab:pink": "#e377c2", "tab:gray": "#7f7f7f",
          "tab:olive": "#bcbd22", "tab:cyan": "#17becf"}


# One open lap log at a time in this process: HDF5 shares a file that the process has open already, so a
# second, concurrent open of a crashed (SWMR) lap would succeed as a plain open and read as "clean".
_OPEN = threading.Lock()


@contextlib.contextmanager
def open_lap(path):
    """`LapReader(path)`, serialized across the server's threads (see `_OPEN`)."""
    with _OPEN, LapReader(path) as lap:
        yield lap


def repair_lap(path: Path) -> tuple[int, bool]:
    """`check_and_repair` of a crashed lap, the original kept as ``<lap>.crashed`` (while no page reads it)."""
    with _OPEN:
        return check_and_repair(path, keep_original=True)


def lap_key(name: str) -> str:
    """The lap's name as the zone spec keys it (``five_zone_cw_seed0_lap00``)."""
    for suf in (".hdf5", ".h5"):
        if name.endswith(suf):
            return name[: -len(suf)]
    return name


def color_hex(color: str) -> str:
    if to_hex is not None:
        try:
            return to_hex(color)
        except ValueError:
            pass
    return _TAB10.get(color, "#888888")


def task_table() -> list[dict]:
    """The registered driving tasks as the pages show them."""
    return [{"id": t.id, "name": t.name, "color": color_hex(t.color)} for t in get_tasks()]


def runs(zones: np.ndarray) -> list[dict]:
    """Consecutive frames of one zone: ``[{start, end, zone}]`` (half-open)."""
    z = np.asarray(zones)
    if len(z) == 0:
        return []
    cut = np.flatnonzero(np.diff(z) != 0) + 1
    starts = np.r_[0, cut]
    ends = np.r_[cut, len(z)]
    return [{"start": int(a), "end": int(b), "zone": int(z[a])} for a, b in zip(starts, ends)]


@dataclass
class LapEntry:
    """One line of the lap list: a lap that opens, or a file that does not (`error`)."""

    name: str
    path: Path
    direction: str | None = None
    frames: int = 0
    duration_s: float = 0.0
    zones: list[int] | None = None
    writer_state: str | None = None
    error: str | None = None

    def as_json(self) -> dict:
        return {"name": self.name, "direction": self.direction, "frames": self.frames,
                "duration_s": round(self.duration_s, 3), "zones": self.zones, "writer_state": self.writer_state,
                "error": self.error, "repair": repair_command(self.path) if self.writer_state == "crashed" else None}


def repair_command(path: Path) -> str:
    return f"hmt laplog check files={path} repair=true keep_original=true"


def duration(timestamps: np.ndarray, rates: np.ndarray) -> float:
    if len(timestamps) == 0:
        return 0.0
    last = 1.0 / float(rates[-1]) if len(rates) and rates[-1] > 0 else 0.0
    return float(timestamps[-1] - timestamps[0]) + last


def list_laps(folder) -> list[LapEntry]:
    """Every lap log of `folder` (as the editor finds them), each opened and summarized; a file that does
    not open is an entry with its one-line error, so one bad file does not hide the others."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ConfigError("no such folder (data= names a folder of lap logs)", path=folder)
    out = []
    for p in find_laps(folder):
        e = LapEntry(p.name, p)
        try:
            with open_lap(p) as lap:
                z = lap.array("zone")
                e.direction, e.frames, e.writer_state = lap.direction, len(lap), lap.writer_state
                e.duration_s = duration(lap.array("timestamp"), lap.array("frame_rate"))
                e.zones = sorted({int(v) for v in np.unique(z)})
        except HmtError as err:
            e.error = str(err)
        out.append(e)
    return out


def find_lap(folder, name: str) -> Path:
    """The lap log `name` of `folder` (a name the lap list gave; nothing outside the folder)."""
    for p in find_laps(Path(folder)):
        if p.name == name:
            return p
    raise LapLogError("no such lap in the data folder", path=Path(folder) / name)


def _expert_series(e: np.ndarray) -> list | None:
    """The simulator's noise-free expert steering for the page (None for a lap that has none: a car's)."""
    if not len(e) or np.isnan(e).all():
        return None
    return [None if np.isnan(v) else round(float(v), 3) for v in e]


def lap_series(path: Path, spec: ZoneSpec | None) -> dict:
    """A lap's per-frame series for its page: steering in [-100, 100] (the lap's own calibration), the
    simulator's noise-free expert steering (None on a car's lap), throttle pulse, timestamps, the log's
    zones and the zones after the spec (what the editor writes)."""
    with open_lap(path) as lap:
        steer = np.array([lap.calibration.to_steering(float(v)) for v in lap.array("steering_pwm")], np.float64)
        zones = lap.array("zone")
        info = {"name": path.name, "key": lap_key(path.name), "direction": lap.direction, "frames": len(lap),
                "writer_state": lap.writer_state, "frame_shape": list(lap.frame_shape),
                "timestamp": lap.array("timestamp").tolist(), "steering": np.round(steer, 3).tolist(),
                "throttle_pwm": lap.array("throttle_pwm").tolist(), "zone_log": zones.tolist(),
                "expert_steering": _expert_series(lap.array("expert_steering")),
                "duration_s": duration(lap.array("timestamp"), lap.array("frame_rate"))}
    ranges = spec.ranges_for(path) if spec is not None else None
    info["spec_ranges"] = None if ranges is None else [{"start": r.start, "end": r.end, "zone": r.zone} for r in ranges]
    labelled = zones
    info["spec_error"] = None
    if spec is not None:
        try:
            labelled, _ = spec.apply(path, zones)
        except HmtError as e:
            info["spec_error"] = str(e)
    info["zone"] = np.asarray(labelled).tolist()
    info["runs"] = runs(labelled)
    return info


def frame_png(path: Path, index: int, eye: str = "left") -> bytes:
    """Frame `index` of one eye as PNG (lossless: the page shows the recorded pixels)."""
    if eye not in ("left", "right"):
        raise ConfigError(f"eye must be left or right, got {eye!r}")
    with open_lap(path) as lap:
        if not 0 <= index < len(lap):
            raise LapLogError(f"frame {index} out of range (lap has {len(lap)} frames)", path=path)
        rgb = lap[index][eye]
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[:, :, ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:  # pragma: no cover
        raise HmtError("cannot encode the frame as PNG", path=path)
    return buf.tobytes()


# --- the zone spec -----------------------------------------------------------------------------------
def load_zone_spec(path: Path) -> tuple[ZoneSpec | None, dict, str | None]:
    """(the spec or None, its raw mapping, the error that makes it unusable or None). A missing file is an
    empty spec (no error); an unreadable or invalid one (overlapping ranges, ...) keeps its error, so the
    pages say so and saving is refused until it is fixed (the file is never overwritten then)."""
    if not path.exists():
        return None, {"format": ZONES_FORMAT, "version": ZONES_VERSION, "laps": {}}, None
    try:
        raw = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError) as e:
        return None, {}, f"{path}: zone spec: cannot be read ({str(e).splitlines()[0]})"
    try:
        return ZoneSpec.from_mapping(raw, source=str(path)), raw, None
    except HmtError as e:
        return None, raw if isinstance(raw, dict) else {}, str(e)


def spec_ranges(frames: int, runs_in: list, exclude: list) -> list[dict]:
    """The zone spec's ranges for one lap from the page's edit: `runs_in` (``{start, end, zone}``, which
    must tile ``[0, frames)`` without overlap) with the `exclude` ranges (``{start, end}``) cut out as
    zone -1 (unlabelled: the editor keeps them only with ``allow_unlabelled=true``, and no dataset trains
    on them). Raises ConfigError naming the problem (overlap, a gap, out of range)."""
    label = np.full(frames, -2, dtype=np.int64)
    for k, r in enumerate(sorted(runs_in, key=lambda r: int(r["start"]))):
        a, b, z = int(r["start"]), int(r["end"]), int(r["zone"])
        if not 0 <= a < b <= frames:
            raise ConfigError(f"zone range {k} [{a}, {b}) is outside the lap's {frames} frames")
        if z != -1 and not 1 <= z <= 127:
            raise ConfigError(f"zone range {k} [{a}, {b}): zone must be a task id in [1, 127] (or -1), got {z}")
        if (label[a:b] != -2).any():
            raise ConfigError(f"zone ranges overlap at frame {a + int(np.argmax(label[a:b] != -2))}")
        label[a:b] = z
    if (label == -2).any():
        raise ConfigError(f"zone ranges leave frame {int(np.argmax(label == -2))} without a zone")
    for r in exclude:
        a, b = int(r["start"]), int(r["end"])
        if not 0 <= a < b <= frames:
            raise ConfigError(f"exclude range [{a}, {b}) is outside the lap's {frames} frames")
        label[a:b] = -1
    return runs(label)


def save_zone_spec(spec_path: Path, raw: dict, key: str, ranges: list[dict]) -> dict:
    """Write `raw` with lap `key`'s ranges replaced by `ranges`, atomically (a hidden temporary file in
    the same folder, fsynced, then `os.replace`); the result is checked with the editor's own parser
    first, so a spec the editor would refuse is never written. Other laps' entries are kept as they were;
    this lap's ranges that the edit left unchanged keep their ``options``. Returns the mapping written."""
    out = {"format": ZONES_FORMAT, "version": ZONES_VERSION, "laps": dict((raw or {}).get("laps") or {})}
    kept: dict[tuple, list] = {}  # a range the edit left as it was keeps its `options` (hmt-zones v2)
    for k in [k for k in out["laps"] if lap_key(str(k)) == key]:
        for item in out["laps"].pop(k) or []:
            if isinstance(item, dict) and item.get("options"):
                kept[(item.get("start"), item.get("end"), item.get("zone"))] = item["options"]
    new = []
    for r in ranges:
        item = {"start": r["start"], "end": r["end"], "zone": r["zone"]}
        if (r["start"], r["end"], r["zone"]) in kept:
            item["options"] = kept[(r["start"], r["end"], r["zone"])]
        new.append(item)
    out["laps"][key] = new
    ZoneSpec.from_mapping(out, source=str(spec_path))
    text = (f"# {ZONES_FORMAT} v{ZONES_VERSION}, written by `hmt view` (docs/lap-log.md, the zone spec)\n"
            + yaml.safe_dump(out, sort_keys=False, default_flow_style=None))
    spec_path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{spec_path.name}.", suffix=".tmp", dir=spec_path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, spec_path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return out
