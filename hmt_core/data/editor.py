"""The post-processing editor: hmt-lap logs -> hmt-frames files (paper, section "Data Labeling").

For every lap: steering PWM -> [-100, 100] with the vehicle's calibration (the lap's own
``pwm_calibration`` by default; each side of centre linear, clamped; pulses beyond the end points are
counted and reported), both camera frames resized to 168x94 (area interpolation) and stacked into the
6-channel input (`hmt_core.data.preprocess.stereo_to_input`), zone labels from the log's ground truth and/or
a zone-spec file of frame ranges per lap. Frames still unlabelled (-1) are refused unless
``allow_unlabelled``. Outputs are written atomically; inputs are only ever opened read-only.

Command line (a Hydra app, ``conf/edit.yaml``)::

    python -m hmt_core.edit input=data/laps output=data/frames [zone_spec=zones.yaml]
        [calibration='{left_us: 1100, center_us: 1500, right_us: 1900}'] [allow_unlabelled=true]

Library: `process_lap` (one lap) and `process_folder` (a folder, file or list of them; laps whose
output exists and was made from the same lap with the same settings are reused, not redone).
The zone-spec format is in ``docs/lap-log.md``.
"""
from __future__ import annotations

import itertools
import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from .calibration import PwmCalibration
from hmt_core.config import to_plain
from hmt_core.errors import ConfigError, HmtError, LapLogError
from .frames import COMPRESSION, FramesFile, FramesWriter
from .frames import VERSION as FRAMES_VERSION
from .laplog import CRASHED, LIVE, LapReader, option_mask, single_options, write_error
from .preprocess import NET_HW, stereo_to_input

LAP_SUFFIXES = (".h5", ".hdf5")
OUT_SUFFIX = ".frames.h5"
PARTIAL = ".partial"  # a car session's file before it is published (kept by a crash)
BATCH = 32
ZONES_FORMAT = "hmt-zones"
ZONES_VERSION = 2  # 2 added a range's optional `options`; version 1 files read as before
ZONES_READS = (1, 2)


# --- zone spec -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ZoneRange:
    start: int
    end: int | None  # exclusive; None = to the end of the lap
    zone: int
    options: tuple[int, ...] | None = None  # the option set of these frames (None: the zone alone)


@dataclass
class ZoneSpec:
    """Zone labels as frame ranges per lap (format ``hmt-zones`` v1, see ``docs/lap-log.md``).

    Keys are lap file names with or without the suffix (``cw_lap00.h5`` or ``cw_lap00``). Ranges are
    half-open ``[start, end)``; ``end`` omitted or null runs to the lap's end. Ranges of one lap may
    not overlap. A range overrides the log's label; frames no range covers keep the log's label."""

    laps: dict[str, list[ZoneRange]] = field(default_factory=dict)
    source: str = "<zone spec>"

    @classmethod
    def load(cls, path) -> ZoneSpec:
        import yaml

        path = Path(path)
        if not path.is_file():
            raise ConfigError("zone spec: no such file", path)
        try:
            data = yaml.safe_load(path.read_text())
        except yaml.YAMLError as e:
            raise ConfigError(f"zone spec: not valid YAML ({str(e).splitlines()[0]})", path) from None
        return cls.from_mapping(data, source=str(path))

    @classmethod
    def from_mapping(cls, data, source: str = "<zone spec>") -> ZoneSpec:
        def bad(msg):
            return ConfigError(f"zone spec: {msg}", source)

        if not isinstance(data, Mapping) or "laps" not in data:
            raise bad("expected a mapping with a 'laps' key")
        if "format" in data and data["format"] != ZONES_FORMAT:
            raise bad(f"format is {data['format']!r}, expected {ZONES_FORMAT!r}")
        if "version" in data and data["version"] not in ZONES_READS:
            raise bad(f"unsupported version {data['version']!r} (this editor knows {', '.join(map(str, ZONES_READS))})")
        unknown = set(data) - {"format", "version", "laps"}
        if unknown:
            raise bad(f"unknown top-level keys {sorted(unknown)}")
        laps_in = data["laps"] or {}
        if not isinstance(laps_in, Mapping):
            raise bad("'laps' must map lap names to lists of ranges")
        laps: dict[str, list[ZoneRange]] = {}
        for lap, items in laps_in.items():
            if not isinstance(items, list):
                raise bad(f"laps.{lap}: expected a list of ranges")
            ranges = []
            for k, item in enumerate(items):
                where = f"laps.{lap}[{k}]"
                options = None
                if isinstance(item, Mapping):
                    extra = set(item) - {"start", "end", "zone", "options"}
                    if extra or "start" not in item or "zone" not in item:
                        raise bad(f"{where}: a range is {{start, end, zone, options}} (end and options optional), "
                                  f"got {dict(item)}")
                    start, end, zone = item["start"], item.get("end"), item["zone"]
                    options = item.get("options")
                elif isinstance(item, list) and len(item) == 3:
                    start, end, zone = item
                else:
                    raise bad(f"{where}: a range is {{start: S, end: E, zone: Z}} or [S, E, Z], got {item!r}")
                for name, v in (("start", start), ("zone", zone), ("end", end)):
                    if not (v is None and name == "end") and (not isinstance(v, int) or isinstance(v, bool)):
                        raise bad(f"{where}: {name} must be an integer, got {v!r}")
                if start < 0 or (end is not None and end <= start):
                    raise bad(f"{where}: need 0 <= start < end, got start={start} end={end}")
                if zone != -1 and not 1 <= zone <= 127:
                    raise bad(f"{where}: zone must be a task id in [1, 127] (or -1), got {zone}")
                if options is not None:
                    if (not isinstance(options, list) or not options
                            or not all(isinstance(o, int) and not isinstance(o, bool) and 1 <= o <= 31 for o in options)):
                        raise bad(f"{where}: options must be a list of task ids in [1, 31], got {options!r}")
                    if zone not in options:
                        raise bad(f"{where}: options {options} must hold the range's zone {zone}")
                    options = tuple(sorted(set(options)))
                ranges.append(ZoneRange(start, end, zone, options))
            ordered = sorted(ranges, key=lambda r: r.start)
            for a, b in itertools.pairwise(ordered):
                if a.end is None or a.end > b.start:
                    raise bad(f"laps.{lap}: ranges starting at {a.start} and {b.start} overlap")
            key = _lap_key(str(lap))
            if key in laps:
                raise bad(f"laps.{lap}: the lap is listed twice")
            laps[key] = ordered
        return cls(laps, source)

    def ranges_for(self, lap_path) -> list[ZoneRange] | None:
        return self.laps.get(_lap_key(Path(lap_path).name))

    def apply_options(self, lap_path, options: np.ndarray, zones: np.ndarray) -> np.ndarray:
        """The option sets of one lap's frames: a range's `options` where given, its zone alone where not (a
        relabelled frame's logged options no longer hold), the log's elsewhere. Call after `apply`."""
        ranges = self.ranges_for(lap_path)
        if ranges is None:
            return options
        out = options.copy()
        for r in ranges:
            end = len(out) if r.end is None else r.end
            out[r.start:end] = option_mask(r.options) if r.options else single_options(zones[r.start:end])
        return out

    def apply(self, lap_path, zones: np.ndarray) -> tuple[np.ndarray, str]:
        """(labels, where they came from: 'log', 'spec' or 'log+spec') for one lap's frames."""
        ranges = self.ranges_for(lap_path)
        if ranges is None:
            return zones, "log"
        n = len(zones)
        out = zones.copy()
        covered = np.zeros(n, bool)
        for r in ranges:
            end = n if r.end is None else r.end
            if end > n or r.start >= n:
                raise ConfigError(f"zone spec: laps.{_lap_key(Path(lap_path).name)}: range [{r.start}, {r.end}) "
                                  f"is past the lap's {n} frames", self.source)
            out[r.start:end] = r.zone
            covered[r.start:end] = True
        return out, "spec" if covered.all() else "log+spec"


def _lap_key(name: str) -> str:
    for suf in LAP_SUFFIXES:
        if name.endswith(suf):
            return name[: -len(suf)]
    return name


def _as_zone_spec(zone_spec) -> ZoneSpec | None:
    if zone_spec is None or isinstance(zone_spec, ZoneSpec):
        return zone_spec
    if isinstance(zone_spec, (str, Path)):
        return ZoneSpec.load(zone_spec)
    if isinstance(zone_spec, Mapping):
        return ZoneSpec.from_mapping(to_plain(zone_spec))
    raise ConfigError(f"zone_spec: expected a path or a mapping, got {type(zone_spec).__name__}")


# --- calibration -----------------------------------------------------------------------------------
def resolve_calibration(calibration, lap: LapReader) -> PwmCalibration:
    """The calibration for one lap: `calibration` may be None (the lap's own), a `PwmCalibration`, a
    mapping {left_us, center_us, right_us} for every lap, or a mapping vehicle name -> such a mapping
    (laps of vehicles not listed use their own)."""
    calibration = to_plain(calibration)
    if calibration is None:
        return lap.calibration
    if isinstance(calibration, PwmCalibration):
        return calibration
    if not isinstance(calibration, Mapping):
        raise ConfigError(f"calibration: expected {{left_us, center_us, right_us}}, got {calibration!r}")
    keys = {"left_us", "center_us", "right_us"}
    if keys & set(calibration):
        entry, where = calibration, "calibration"
    else:
        vehicle = lap.attrs["vehicle"]
        if vehicle not in calibration:
            return lap.calibration
        entry, where = calibration[vehicle], f"calibration.{vehicle}"
    if not isinstance(entry, Mapping) or set(entry) != keys:
        raise ConfigError(f"{where}: expected exactly the keys left_us, center_us, right_us, got {entry!r}")
    try:
        return PwmCalibration.from_mapping(entry)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where}: {e}") from None


# --- one lap ---------------------------------------------------------------------------------------
def output_name(lap_path) -> str:
    """``cw_lap00.h5`` -> ``cw_lap00.frames.h5`` (a ``.lap`` before the suffix is dropped too)."""
    stem = _lap_key(Path(lap_path).name)
    return stem.removesuffix(".lap") + OUT_SUFFIX


def lap_labels(lap: LapReader, spec: ZoneSpec | None, allow_unlabelled: bool) -> tuple[np.ndarray, str]:
    """(zone per frame, 'log' | 'spec' | 'log+spec'); refuses unlabelled frames unless allowed."""
    zones, source = spec.apply(lap.path, lap.array("zone")) if spec else (lap.array("zone"), "log")
    unlabelled = np.flatnonzero(zones == -1)
    if len(unlabelled) and not allow_unlabelled:
        raise LapLogError(f"{len(unlabelled)} of {len(zones)} frames are unlabelled (zone -1), the first at "
                          f"frame {unlabelled[0]}; label them in a zone spec or set allow_unlabelled=true",
                          lap.path)
    return zones, source


def _params(lap: LapReader, calib: PwmCalibration, spec: ZoneSpec | None, allow_unlabelled: bool) -> dict:
    """What the output depends on; stored in the output so a rerun can tell whether it may reuse it."""
    ranges = spec.ranges_for(lap.path) if spec else None
    return {"source_name": lap.path.name, "source_frames": len(lap),
            "source_created_utc": lap.attrs["created_utc"], "calibration": calib.as_dict(),
            "zone_ranges": None if ranges is None else [[r.start, r.end, r.zone] + ([list(r.options)] if r.options else [])
                                                        for r in ranges],
            "allow_unlabelled": bool(allow_unlabelled), "frame_hw": list(NET_HW)}


def _summary_of(frames: FramesFile, src: Path, reused: bool) -> dict:
    a = frames.attrs
    zones, counts = np.unique(frames.zone, return_counts=True)
    return {"source": str(src), "output": str(frames.path), "direction": frames.direction, "frames": len(frames),
            "zones": {int(z): int(c) for z, c in zip(zones, counts)},
            "unlabelled": int(np.sum(frames.zone == -1)),
            "steering_out_of_range": int(a.get("steering_out_of_range", 0)),
            "calibration": json.loads(a.get("steering_calibration", "{}")),
            "zone_source": a.get("zone_source", "?"), "writer_state": a.get("source_writer_state", "?"),
            "reused": reused}


def _reusable(dst: Path, params: dict) -> tuple[FramesFile | None, str]:
    """(the existing output if it can be reused, else None, and why not)."""
    try:
        frames = FramesFile(dst)
    except LapLogError as e:
        return None, f"is not a valid hmt-frames file ({e.message})"
    if frames.version < FRAMES_VERSION:  # made before the format gained a dataset: edit it again
        frames.close()
        return None, f"was made by an older editor (hmt-frames version {frames.version})"
    stored = frames.attrs.get("edit_params")
    try:
        same = stored is not None and json.loads(stored) == json.loads(json.dumps(params))
    except ValueError:
        same = False
    if not same:
        frames.close()
        return None, "was made from another lap or with other settings"
    return frames, ""


def process_lap(src, dst, calibration=None, zone_spec=None, allow_unlabelled: bool = False, *,
                overwrite: bool = False, progress: bool = True, compression: str | None = COMPRESSION,
                _reuse: bool = False) -> dict:
    """Edit one lap log `src` into the hmt-frames file `dst` (a folder: ``<dst>/<output_name(src)>``).

    Returns a summary: source, output, direction, frames, zones {zone: frames}, unlabelled,
    steering_out_of_range, calibration, zone_source, writer_state, reused. Refuses an existing `dst`
    unless ``overwrite``. Nothing is written when a check fails (unlabelled frames, bad zone spec)."""
    from tqdm import tqdm

    src, dst = Path(src), Path(dst)
    if dst.is_dir():
        dst = dst / output_name(src)
    spec = _as_zone_spec(zone_spec)
    with LapReader(src) as lap:
        if src.resolve() == dst.resolve():
            raise HmtError("the output would replace the input lap log", dst)
        calib = resolve_calibration(calibration, lap)
        params = _params(lap, calib, spec, allow_unlabelled)
        if dst.exists():
            existing, why = _reusable(dst, params) if _reuse else (None, "exists already")
            if existing is not None:
                with existing:
                    return _summary_of(existing, src, reused=True)
            if not overwrite:
                raise HmtError(f"output {why}; refusing to overwrite it (set overwrite=true)", dst)
        pwm = lap.array("steering_pwm")
        steering = calib.to_steering(pwm).astype(np.float32)
        out_of_range = int(calib.out_of_range(pwm).sum())
        zones, zone_source = lap_labels(lap, spec, allow_unlabelled)
        options = spec.apply_options(src, lap.array("options"), zones) if spec else lap.array("options")
        attrs = dict(lap.attrs)
        attrs.update(
            source_format=attrs.pop("format"), source_version=attrs.pop("version"), source_file=src.name,
            source_frames=len(lap), source_writer_state=lap.writer_state,
            steering_calibration=json.dumps(calib.as_dict()), steering_out_of_range=out_of_range,
            zone_source=zone_source, edit_params=json.dumps(params),
            edited_utc=datetime.now(timezone.utc).isoformat(timespec="seconds"))
        throttle, rate, ts = lap.array("throttle_pwm"), lap.array("frame_rate"), lap.array("timestamp")
        expert = lap.array("expert_steering")
        with FramesWriter(dst, attrs=attrs, frame_hw=NET_HW, overwrite=overwrite,
                          compression=compression) as w:
            bar = tqdm(total=len(lap), unit="frame", desc=src.name, disable=not progress, leave=False)
            buf: list[np.ndarray] = []
            for i, frame in enumerate(lap):
                buf.append(stereo_to_input(frame["left"], frame["right"], NET_HW))
                if len(buf) == BATCH or i == len(lap) - 1:
                    lo = i + 1 - len(buf)
                    sl = slice(lo, i + 1)
                    w.append(np.stack(buf), steering[sl], zones[sl], throttle[sl], rate[sl], ts[sl], options[sl],
                             expert[sl])
                    bar.update(len(buf))
                    buf = []
            bar.close()
    with FramesFile(dst) as frames:
        return _summary_of(frames, src, reused=False)


# --- many laps -------------------------------------------------------------------------------------
def is_partial(path) -> bool:
    """``car_X.partial.h5``: a recording that was never published (its recorder was killed, or is live)."""
    return _lap_key(Path(path).name).endswith(PARTIAL)


def find_laps(src) -> list[Path]:
    """Lap logs named by `src`: a file, a folder (its ``*.h5``/``*.hdf5`` files, not hidden ones, not
    ``*.frames.h5`` outputs; ``*.partial.h5`` files, recordings that were never published, are
    included: `process_folder` edits the committed frames of a dead one and skips a live one) or a
    list of those."""
    items = [src] if isinstance(src, (str, Path)) else list(to_plain(src))
    laps: list[Path] = []
    for item in items:
        p = Path(str(item))
        if p.is_dir():
            laps += sorted(q for q in p.iterdir() if q.is_file() and q.suffix in LAP_SUFFIXES
                           and not q.name.startswith(".") and not q.name.endswith(OUT_SUFFIX))
        elif p.exists():
            laps.append(p)
        else:
            raise LapLogError("no such file or folder", p)
    names = [p.name for p in laps]
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise HmtError(f"two input laps share the name {min(dup)!r}; their outputs would collide")
    return laps


def process_folder(src_dir, dst_dir, calibration=None, zone_spec=None, allow_unlabelled: bool = False, *,
                   overwrite: bool = False, progress: bool = True, compression: str | None = COMPRESSION,
                   report=None) -> list[dict]:
    """Edit every lap log of `src_dir` (a folder, a file, or a list of them) into `dst_dir`.

    A lap whose output exists, is valid and was made from the same lap with the same settings is
    reused (its summary has ``reused=True``); an output that exists but differs is an error unless
    ``overwrite``. Every lap is validated before any is edited, so a bad input fails fast.
    A ``*.partial.h5`` lap (a recording never published: its recorder was killed) is edited from its
    committed frames, and a line says so; one that a recorder is writing now is skipped, and a line
    says so. `report(summary)` is called after each lap (the CLI prints a line)."""
    from tqdm import tqdm

    laps = find_laps(src_dir)
    if not laps:
        raise HmtError("no lap logs (*.h5, *.hdf5) found", src_dir if isinstance(src_dir, (str, Path)) else None)
    dst_dir = Path(dst_dir)
    if any(p.parent.resolve() == dst_dir.resolve() for p in laps) and dst_dir.exists():
        raise HmtError("the output folder must not be the input folder", dst_dir)
    spec = _as_zone_spec(zone_spec)
    skipped = set()
    for p in laps:  # fail before writing anything: every lap readable, labelled, its calibration valid
        with LapReader(p) as lap:
            if is_partial(p):
                if lap.writer_state == LIVE:
                    print(f"note: {p}: a recording in progress (a recorder is writing it now): skipped",
                          flush=True)
                    skipped.add(p)
                    continue
                how = ("its recorder died; " if lap.writer_state == CRASHED else "") + "never published"
                print(f"note: {p}: an unfinished recording ({how}): editing its {len(lap)} committed frames "
                      "(hmt laplog check repair=true makes it a clean file)", flush=True)
            resolve_calibration(calibration, lap)
            lap_labels(lap, spec, allow_unlabelled)
    laps = [p for p in laps if p not in skipped]
    if not laps:
        raise HmtError("no lap logs to edit: every one found is being recorded now",
                       src_dir if isinstance(src_dir, (str, Path)) else None)
    if spec is not None:
        known = {_lap_key(p.name) for p in laps}
        for key in sorted(set(spec.laps) - known):
            print(f"warning: {spec.source}: laps.{key} names no input lap", flush=True)
    if dst_dir.exists() and not dst_dir.is_dir():
        raise HmtError("the output exists and is not a folder", dst_dir)
    try:
        dst_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise write_error(e, dst_dir, "creating the output folder; nothing was written") from None
    out = []
    for p in tqdm(laps, unit="lap", desc="edit", disable=not progress or len(laps) < 2):
        s = process_lap(p, dst_dir / output_name(p), calibration, spec, allow_unlabelled, overwrite=overwrite,
                        progress=progress, compression=compression, _reuse=True)
        out.append(s)
        if report is not None:
            report(s)
    return out


def zone_table(summaries: Iterable[dict]) -> str:
    """A markdown table of frames per zone and direction (plus laps and out-of-range pulses)."""
    summaries = list(summaries)
    counts: dict[int, dict[str, int]] = {}
    laps = {"cw": 0, "ccw": 0}
    for s in summaries:
        laps[s["direction"]] += 1
        for z, c in s["zones"].items():
            row = counts.setdefault(int(z), {"cw": 0, "ccw": 0})
            row[s["direction"]] += c
    lines = ["| zone | cw | ccw | total |", "|---:|---:|---:|---:|"]
    for z in sorted(counts, key=lambda z: (z == -1, z)):
        r = counts[z]
        lines.append(f"| {'unlabelled' if z == -1 else z} | {r['cw']} | {r['ccw']} | {r['cw'] + r['ccw']} |")
    cw, ccw = sum(r["cw"] for r in counts.values()), sum(r["ccw"] for r in counts.values())
    lines.append(f"| all | {cw} | {ccw} | {cw + ccw} |")
    oor = sum(s["steering_out_of_range"] for s in summaries)
    lines.append("")
    lines.append(f"laps: {laps['cw']} cw, {laps['ccw']} ccw; steering pulses outside the calibrated range "
                 f"(clamped to +-100): {oor}")
    return "\n".join(lines)
