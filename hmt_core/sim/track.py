"""Cone tracks as YAML: a closed loop of straight and arc segments, each tagged with a driving task (zone).

A track file (``conf/sim/track/<name>.yaml``, from hmt or a plugin's config folder, or any path)::

    name: five_zone
    lane_width: 1.4          # m, between the two cone rows (centre to centre)
    cone_spacing: 0.7        # m, along each boundary
    cone_radius: 0.06        # m, base radius of a cone (collision and drawing)
    cone_height: 0.18        # m (7-inch cones)
    cone_colors: [[255, 120, 0], [225, 75, 10]]   # two shades of orange, RGB
    cone_pattern: side       # side: one shade per boundary; alternate: shades alternate along a row
    start: {x: 0.0, y: 0.0, heading_deg: 0.0}     # optional; the start/finish line
    segments:
      - {zone: 1, straight: 4.0}                              # length, m
      - {zone: swerve, arc: {radius: 1.5, angle_deg: -40}}   # + turns left (ccw), - right

A zone is a registered driving task's id or name (`hmt_core.tasks.get_tasks()`). A track that does not
close (end pose = start pose), crosses itself or brings two parts of its lane closer than a lane
width, names an unknown zone, or lacks a key is refused with one `ConfigError` line naming the file; so
is a number that is not finite or out of range (the limits below, docs/deploy.md), and a track longer
than `MAX_TRACK_LENGTH` (checked before anything is sampled).

Driving direction: the file's segment order is one way round; `Track.oriented("cw" | "ccw")` gives
the same physical track (same cones) traversed clockwise or counter-clockwise (seen from above, x
east, y north). Arc length `s` runs from the start line in the driving direction; lateral offset is
positive to the left of the driving direction.
"""
from __future__ import annotations

import itertools
import math
import re
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from hmt_core.errors import ConfigError
from hmt_core.tasks import DIRECTIONS, get_tasks

from . import configs

TRACK_KEYS = {"name", "description", "lane_width", "cone_spacing", "cone_radius", "cone_height", "cone_colors",
              "cone_pattern", "start", "segments", "closure_tolerance"}
REQUIRED_KEYS = ("lane_width", "cone_spacing", "segments")
SAMPLE_DS = 0.02  # m between centreline samples
# Limits (one ConfigError line naming the file, the key and the value when one is exceeded). A lap of
# MAX_TRACK_LENGTH is 15-20k frames at 15 fps (7-10 a metre), ~1.5 min of recording per lap and direction
# at the simulator's ~210 frames/s (docs/performance.md); its samples and cones stay small.
MAX_TRACK_LENGTH = 2000.0  # m of centreline in one lap
MAX_SEGMENTS = 1000
MAX_LANE_WIDTH = 10.0  # m
CONE_SPACING_RANGE = (0.05, 10.0)  # m: closer than 5 cm would be millions of cones on a long track
MAX_CONE_RADIUS = 0.5  # m
MAX_CONE_HEIGHT = 2.0  # m
MAX_CLOSURE_TOLERANCE = 1.0  # m
MAX_START_COORD = 1e5  # m, |x| and |y| of the start line
MAX_ARC_ANGLE = 360.0  # deg, |angle_deg| of one arc
MAX_ARC_RADIUS = 1e5  # m (a larger one is a straight to float precision)
MAX_FORKS = 8
MAX_ROUTE_COMBINATIONS = 32  # every combination of routes is built and checked as a loop
ROUTE_NAME = r"[A-Za-z_][A-Za-z0-9_-]*"


@dataclass(frozen=True)
class Segment:
    """One piece of centreline: a straight (radius None) or an arc (signed angle, + = left turn)."""

    index: int
    zone: int
    length: float
    radius: float | None = None
    angle: float = 0.0  # radians, signed
    name: str | None = None  # optional (a destination for the decision engine's planner)
    fork: str | None = None  # the fork whose route this segment is on (None: the main loop)
    route: str | None = None

    @property
    def curvature(self) -> float:
        return 0.0 if self.radius is None else math.copysign(1.0 / self.radius, self.angle)


@dataclass(frozen=True)
class Fork:
    """Where the lane splits into routes that rejoin later: route name -> its segments, in file order."""

    name: str
    index: int  # position in the file's segment list
    routes: dict  # name -> list[Segment]

    def first_zone(self, route: str, reversed_: bool = False) -> int:
        """The driving task a car meets first on `route` (from the split in the file's order, or from the
        rejoin when driving against it)."""
        segs = self.routes[route]
        return (segs[-1] if reversed_ else segs[0]).zone


def _key(choice: dict) -> tuple:
    return tuple(sorted(choice.items()))


def _flatten(items: list, choice: dict) -> list[Segment]:
    out = []
    for it in items:
        out += it.routes[choice[it.name]] if isinstance(it, Fork) else [it]
    return out


def _parse_fork(sd: dict, i: int, where: str, parse_segment, err, taken: list[str]) -> Fork:
    """``{fork: {name: x, routes: {a: [segments], b: [segments]}}}`` -> Fork (one line naming the file if bad)."""
    extra = set(sd) - {"fork"}
    f = sd["fork"]
    if extra or not isinstance(f, dict):
        raise err(f"{where}a fork is {{fork: {{name: <name>, routes: {{<route>: [segments], ...}}}}}}"
                  + (f" (unknown key(s) {sorted(extra)})" if extra else ""))
    bad = set(f) - {"name", "routes"}
    if bad:
        raise err(f"{where}fork: unknown key(s) {sorted(bad)} (allowed: name, routes)")
    name = f.get("name", f"fork{len(taken) + 1}")
    if not isinstance(name, str) or not re.fullmatch(ROUTE_NAME, name):
        raise err(f"{where}fork: 'name' must be a name (letters, digits, '_', '-'), got {name!r}")
    if name in taken:
        raise err(f"{where}fork: the name {name!r} is taken by another fork")
    routes = f.get("routes")
    if not isinstance(routes, dict) or len(routes) < 2:
        n = len(routes) if isinstance(routes, dict) else 0
        raise err(f"{where}fork {name!r}: needs at least two routes under 'routes' (a fork with {n} route"
                  f"{'' if n == 1 else 's'} is no fork)")
    out = {}
    for r, segs in routes.items():
        if not isinstance(r, str) or not re.fullmatch(ROUTE_NAME, r):
            raise err(f"{where}fork {name!r}: a route name must be a name (letters, digits, '_', '-'), got {r!r}")
        if not isinstance(segs, list) or not segs:
            raise err(f"{where}fork {name!r}: route {r!r} must be a list of at least one segment")
        out[r] = [replace(parse_segment(sd2, i, f"{where}fork {name!r}: route {r!r}: segment {k + 1}: "), fork=name, route=r)
                  for k, sd2 in enumerate(segs)]
    return Fork(name, i, out)


def _check_forks(items, forks, pose0, lane, cone_r, err, tol) -> None:
    """Each fork's routes rejoin (same end pose from the same start), part (somewhere further apart than a
    lane and a cone, then never close again until the merge) and start with different driving tasks."""
    for f in forks:
        before = []
        for it in items:
            if it is f:
                break
            before += it.routes[next(iter(it.routes))] if isinstance(it, Fork) else [it]
        _, start = Track._integrate(before, pose0)
        ends, lines = {}, {}
        for r, segs in f.routes.items():
            _, ends[r] = Track._integrate(segs, start)
            lines[r] = _polyline(segs, start)
        names = list(f.routes)
        r0 = names[0]
        for r in names[1:]:
            gap = math.hypot(ends[r][0] - ends[r0][0], ends[r][1] - ends[r0][1])
            dh = math.degrees((ends[r][2] - ends[r0][2] + math.pi) % (2 * math.pi) - math.pi)
            if gap > tol or abs(dh) > 1.0:
                raise err(f"fork {f.name!r}: route {r!r} ends {gap:.3f} m from where route {r0!r} ends (heading off by "
                          f"{dh:.1f} deg): the routes of a fork must rejoin (tolerance {tol} m, 1 deg)")
        need = lane + 2 * cone_r
        for a, b in itertools.combinations(names, 2):
            za, zb = f.routes[a][0].zone, f.routes[b][0].zone
            if za == zb or f.routes[a][-1].zone == f.routes[b][-1].zone:
                raise err(f"fork {f.name!r}: routes {a!r} and {b!r} start (or end) with the same driving task: a car "
                          "chooses between routes by their tasks, so each route must begin and end with its own")
            pa, pb = lines[a], lines[b]
            d = np.sqrt(((pb[:, None, :] - pa[None, :, :]) ** 2).sum(-1)).min(axis=1)  # route b's samples to route a
            apart = d >= need
            if not apart.any():
                raise err(f"fork {f.name!r}: routes {a!r} and {b!r} never part (their centrelines stay within "
                          f"{need:.2f} m, a lane and a cone, of each other): their lanes overlap")
            first, last = int(np.argmax(apart)), len(apart) - 1 - int(np.argmax(apart[::-1]))
            if not apart[first:last + 1].all():
                k = first + int(np.argmin(apart[first:last + 1]))
                raise err(f"fork {f.name!r}: routes {a!r} and {b!r} come back within {d[k]:.2f} m of each other near "
                          f"({pb[k, 0]:.2f}, {pb[k, 1]:.2f}) m before they rejoin: their lanes overlap")


def _polyline(segs: list[Segment], start, ds: float = 0.1) -> np.ndarray:
    pts = []
    x, y, h = start
    for seg in segs:
        n = max(2, math.ceil(seg.length / ds))
        u = np.linspace(0.0, seg.length, n)
        if seg.radius is None:
            pts.append(np.stack([x + u * math.cos(h), y + u * math.sin(h)], 1))
        else:
            k = seg.curvature
            h2 = h + k * u
            pts.append(np.stack([x + (np.sin(h2) - math.sin(h)) / k, y - (np.cos(h2) - math.cos(h)) / k], 1))
        x, y, h = Track._integrate([seg], (x, y, h))[1]
    return np.concatenate(pts)


def _union_cones(variants: list, lane: float, cone_r: float, spacing: float):
    """The cones of every combination of routes, once each (one of two closer than half a spacing), less
    those inside another route's lane."""
    cones = np.concatenate([v.cones for v in variants])
    shade = np.concatenate([v.cone_shade for v in variants])
    side = np.concatenate([v.cone_side for v in variants])
    keep = np.ones(len(cones), bool)
    for i in range(len(cones)):
        if keep[i]:
            d = np.hypot(*(cones[i + 1:] - cones[i]).T)
            keep[i + 1:][d < spacing / 2] = False
    inside_limit = lane / 2 - 2 * cone_r
    for v in variants:
        step = max(1, round(0.05 / v.ds))
        line = np.stack([v.x[::step], v.y[::step]], 1)
        for lo in range(0, len(cones), 256):
            c = cones[lo:lo + 256]
            d = np.sqrt(((c[:, None, :] - line[None]) ** 2).sum(-1)).min(1)
            keep[lo:lo + 256] &= d >= inside_limit
    return cones[keep], shade[keep], side[keep]


def _fork_spans(v, items) -> list[tuple[str, float, float]]:
    """(fork, split s, rejoin s) of a combination of routes, in the file's order (ccw instances)."""
    out, s = [], 0.0
    for it in items:
        if isinstance(it, Fork):
            n = sum(sg.length for sg in it.routes[v.route[it.name]])
            out.append((it.name, s, s + n))
            s += n
        else:
            s += it.length
    if v.reversed:
        out = [(n, (v.length - b) % v.length, (v.length - a) % v.length) for n, a, b in out]
    return sorted(out, key=lambda sp: sp[1])


def bundled_tracks() -> list[str]:
    """Names of the tracks on the search path (hmt's ``conf/sim/track`` and every plugin's)."""
    return configs.bundled("track")


def find_track_file(name_or_path: str | Path) -> Path:
    """A bundled track name or a path to a YAML file -> the file (ConfigError if there is none)."""
    return configs.find_file("track", name_or_path)


def track_name(name_or_path: str | Path) -> str:
    """The name a track's laps are filed under (its file's ``name``, else the file's stem), without building it."""
    path = find_track_file(name_or_path)
    data = configs.read_yaml(path)
    name = data.get("name") if isinstance(data, dict) else None
    return str(name) if name else path.stem


def track_has_forks(name_or_path: str | Path) -> bool:
    """Whether a track file has a fork among its segments, read from the file without building the track."""
    data = configs.read_yaml(find_track_file(name_or_path))
    segs = data.get("segments") if isinstance(data, dict) else None
    return any(isinstance(seg, dict) and "fork" in seg for seg in (segs if isinstance(segs, list) else []))


def _num(d: dict, key: str, err, where: str = "", positive: bool = True, low: float | None = None,
         high: float | None = None) -> float:
    if key not in d:
        raise err(f"{where}missing key {key!r}")
    try:
        return configs.check_number(d[key], key, positive=positive, low=low, high=high, where=where)
    except ConfigError as e:
        raise err(e.message) from None


def _resolve_zone(z, tasks, err, where: str) -> int:
    if isinstance(z, bool) or not isinstance(z, (int, str)):
        raise err(f"{where}zone must be a task id or name, got {z!r}")
    for t in tasks:
        if t.id == z or t.name == z:
            return t.id
    raise err(f"{where}unknown zone {z!r} (registered driving tasks: "
              f"{', '.join(f'{t.id}={t.name}' for t in tasks) or 'none'})")


_PAIR_BUDGET = 1 << 18  # sample pairs compared at once by the self-clearance check (~10 MB)


def _grid_pairs(x: np.ndarray, y: np.ndarray, cell: float, budget: int = _PAIR_BUDGET):
    """Every pair (i, j) of points whose grid cells (squares of side `cell`) touch: a superset of the
    pairs closer than `cell`. Yields index arrays of at most ~`budget` pairs each (bounded memory)."""
    gx = np.floor((x - x.min()) / cell).astype(np.int64)
    gy = np.floor((y - y.min()) / cell).astype(np.int64)
    h = int(gy.max()) + 2  # column height with one empty row, so gy - 1 and gy + 1 never alias
    key = gx * h + gy
    order = np.argsort(key, kind="stable")
    keys, start, count = np.unique(key[order], return_index=True, return_counts=True)
    for off in (0, 1, h - 1, h, h + 1):  # the cell itself, then half its neighbours (each pair once)
        if off == 0:
            a = b = np.arange(len(keys))
        else:
            pos = np.minimum(np.searchsorted(keys, keys + off), len(keys) - 1)
            a = np.flatnonzero(keys[pos] == keys + off)
            b = pos[a]
        na = count[a]
        row_cell = np.repeat(np.arange(len(a)), na)  # one row per point of an `a` cell
        row_pos = start[a][row_cell] + np.arange(len(row_cell)) - np.repeat(np.cumsum(na) - na, na)
        if off == 0:  # pairs inside a cell: the points after this one
            col0 = row_pos + 1
            ncol = start[a][row_cell] + na[row_cell] - col0
        else:
            col0 = start[b][row_cell]
            ncol = count[b][row_cell]
        cum = np.cumsum(ncol)
        r0 = 0
        while r0 < len(ncol):
            base = cum[r0 - 1] if r0 else 0
            r1 = max(r0 + 1, int(np.searchsorted(cum, base + budget, side="right")))
            n = ncol[r0:r1]
            tot = int(n.sum())
            if tot:
                rows = np.repeat(np.arange(r0, r1), n)
                cols = col0[rows] + np.arange(tot) - np.repeat(np.cumsum(n) - n, n)
                yield order[row_pos[rows]], order[cols]
            r0 = r1


@dataclass
class Track:
    """A validated track, sampled along its centreline, with its cones, in one driving direction."""

    name: str
    source: str
    lane_width: float
    cone_spacing: float
    cone_radius: float
    cone_height: float
    cone_colors: np.ndarray  # (2, 3) uint8 RGB
    segments: list[Segment]
    length: float
    direction: str  # direction of travel of this instance: cw | ccw
    s: np.ndarray  # (N,) arc length of samples, uniform, [0, length)
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray  # radians
    curvature: np.ndarray
    zone: np.ndarray  # (N,) int, zone of each sample
    cones: np.ndarray  # (M, 2) cone base centres (the same physical cones in both directions)
    cone_shade: np.ndarray  # (M,) 0 | 1 -> cone_colors index
    cone_side: np.ndarray  # (M,) +1 left / -1 right boundary of the file's segment order
    reversed: bool = False  # True when this instance runs against the file's segment order
    meta: dict = field(default_factory=dict)
    forks: list = field(default_factory=list)  # the file's forks (Fork), in file order; [] for a plain loop
    route: dict = field(default_factory=dict)  # fork name -> the route this instance takes
    fork_spans: list = field(default_factory=list)  # (fork name, split s, rejoin s) in this instance's direction

    # --- loading -------------------------------------------------------------------------------
    @classmethod
    def load(cls, name_or_path: str | Path = "five_zone", direction: str | None = None, tasks=None) -> Track:
        """Load a bundled track by name or any YAML file by path; `direction` None keeps the file's order."""
        path = find_track_file(name_or_path)
        data = configs.read_yaml(path)
        track = cls.from_mapping(data, source=str(path), tasks=tasks)
        return track if direction is None else track.oriented(direction)

    @classmethod
    def from_mapping(cls, data, source: str = "<track>", tasks=None) -> Track:
        """Build and validate a track from its parsed YAML mapping."""

        def err(msg):
            return ConfigError(msg, path=source)

        if not isinstance(data, dict):
            raise err(f"a track file must be a YAML mapping with keys {list(REQUIRED_KEYS)}, got {type(data).__name__}")
        unknown = set(data) - TRACK_KEYS
        if unknown:
            raise err(f"unknown key(s) {sorted(unknown)} (allowed: {sorted(TRACK_KEYS)})")
        for k in REQUIRED_KEYS:
            if k not in data:
                raise err(f"missing key {k!r}")
        if tasks is None:

            tasks = get_tasks()
        lane = _num(data, "lane_width", err, high=MAX_LANE_WIDTH)
        spacing = _num(data, "cone_spacing", err, low=CONE_SPACING_RANGE[0], high=CONE_SPACING_RANGE[1])
        cone_r = _num(data, "cone_radius", err, high=MAX_CONE_RADIUS) if "cone_radius" in data else 0.06
        cone_h = _num(data, "cone_height", err, high=MAX_CONE_HEIGHT) if "cone_height" in data else 0.18
        tol = (_num(data, "closure_tolerance", err, high=MAX_CLOSURE_TOLERANCE)
               if "closure_tolerance" in data else 0.05)
        colors = data.get("cone_colors", [[255, 120, 0], [225, 75, 10]])
        try:
            colors = np.asarray(colors, dtype=np.float64)
            assert colors.shape == (2, 3) and np.all((colors >= 0) & (colors <= 255))
        except (AssertionError, ValueError, TypeError):
            raise err("'cone_colors' must be two RGB triples in 0..255 (two shades of orange)") from None
        pattern = data.get("cone_pattern", "side")
        if pattern not in ("side", "alternate"):
            raise err(f"'cone_pattern' must be 'side' or 'alternate', got {pattern!r}")
        start = data.get("start", {}) or {}
        if not isinstance(start, dict):
            raise err("'start' must be a mapping {x, y, heading_deg}")
        lim = {"positive": False, "low": -MAX_START_COORD, "high": MAX_START_COORD}
        x0 = _num(start, "x", err, "start: ", **lim) if "x" in start else 0.0
        y0 = _num(start, "y", err, "start: ", **lim) if "y" in start else 0.0
        h0 = (math.radians(_num(start, "heading_deg", err, "start: ", False, -360.0, 360.0))
              if "heading_deg" in start else 0.0)

        segs_in = data["segments"]
        if not isinstance(segs_in, list) or len(segs_in) < 2:
            raise err("'segments' must be a list of at least two segments")
        if len(segs_in) > MAX_SEGMENTS:
            raise err(f"'segments': {len(segs_in)} segments, more than the simulator takes ({MAX_SEGMENTS})")
        def parse_segment(sd, i: int, where: str) -> Segment:
            if not isinstance(sd, dict):
                raise err(f"{where}must be a mapping like {{zone: 1, straight: 3.0}}, got {sd!r}")
            if "zone" not in sd:
                raise err(f"{where}missing key 'zone'")
            kinds = [k for k in ("straight", "arc") if k in sd]
            extra = set(sd) - {"zone", "straight", "arc", "name"}
            if len(kinds) != 1 or extra:
                raise err(f"{where}needs exactly one of 'straight: <length>' or 'arc: {{radius, angle_deg}}'"
                          + (f" (unknown key(s) {sorted(extra)})" if extra else ""))
            zone = _resolve_zone(sd["zone"], tasks, err, where)
            name = sd.get("name")
            if name is not None and not isinstance(name, str):
                raise err(f"{where}'name' must be a string, got {name!r}")
            if kinds[0] == "straight":
                return Segment(i, zone, _num(sd, "straight", err, where), name=name)
            a = sd["arc"]
            if not isinstance(a, dict):
                raise err(f"{where}'arc' must be a mapping {{radius, angle_deg}}, got {a!r}")
            r = _num(a, "radius", err, where + "arc: ", high=MAX_ARC_RADIUS)
            ang = math.radians(_num(a, "angle_deg", err, where + "arc: ", False, -MAX_ARC_ANGLE, MAX_ARC_ANGLE))
            if ang == 0:
                raise err(f"{where}arc: 'angle_deg' must not be 0")
            if r < lane / 2 + cone_r:
                raise err(f"{where}arc radius {r} m is too tight for a {lane} m lane "
                          f"(the inner cone row would fold; need > {lane / 2 + cone_r:.2f} m)")
            return Segment(i, zone, r * abs(ang), r, ang, name=name)

        items: list = []  # Segment, or Fork (its routes' segments)
        for i, sd in enumerate(segs_in):
            where = f"segment {i + 1}: "
            if isinstance(sd, dict) and "fork" in sd:
                items.append(_parse_fork(sd, i, where, parse_segment, err, [f.name for f in items if isinstance(f, Fork)]))
            else:
                items.append(parse_segment(sd, i, where))
        forks = [f for f in items if isinstance(f, Fork)]
        if len(forks) > MAX_FORKS:
            raise err(f"'segments': {len(forks)} forks, more than the simulator takes ({MAX_FORKS})")
        segments = _flatten(items, {f.name: next(iter(f.routes)) for f in forks})
        length = sum(sg.length for sg in segments)
        if length > MAX_TRACK_LENGTH:
            raise err(f"track is {length:.0f} m long; the simulator takes tracks up to {MAX_TRACK_LENGTH:.0f} m "
                      "of centreline (MAX_TRACK_LENGTH)")

        args = (data.get("name", Path(source).stem), source, lane, spacing, cone_r, cone_h,
                colors.astype(np.uint8), pattern)
        if not forks:
            return cls._build(*args, segments, (x0, y0, h0), err, tol)
        return cls._build_forked(args, items, forks, (x0, y0, h0), err, tol)

    @classmethod
    def _build_forked(cls, args, items, forks, pose0, err, tol) -> Track:
        """A track with forks: every combination of routes is built and checked as a loop of its own (closure,
        no crossing, lanes apart), the routes of each fork must start alike, rejoin and part; the cones are
        those of every combination, once each, less any that would stand inside another route's lane (so the
        cone rows open where the lanes part and close where they merge)."""
        _check_forks(items, forks, pose0, args[2], args[4], err, tol)
        choices = [dict(zip([f.name for f in forks], c)) for c in itertools.product(*[list(f.routes) for f in forks])]
        if len(choices) > MAX_ROUTE_COMBINATIONS:
            raise err(f"{len(choices)} combinations of routes, more than the simulator takes ({MAX_ROUTE_COMBINATIONS})")
        variants = {}
        for choice in choices:
            where = ", ".join(f"{k}={v}" for k, v in choice.items())

            def verr(msg, where=where):
                return err(f"with routes {where}: {msg}")

            v = cls._build(*args, _flatten(items, choice), pose0, verr, tol)
            v.route = dict(choice)
            variants[_key(choice)] = v
        cones, shade, side = _union_cones(list(variants.values()), args[2], args[4], args[3])
        shared = {"items": items, "forks": forks, "variants": variants}
        for v in variants.values():
            v.cones, v.cone_shade, v.cone_side = cones, shade, side
            v.forks = forks
            v.meta = {**v.meta, "forked": shared}
            v.fork_spans = _fork_spans(v, items)
        return variants[_key(choices[0])]

    # --- routes --------------------------------------------------------------------------------
    def variant(self, route: dict | None) -> Track:
        """This track with the given routes at its forks (fork name -> route name; forks not named keep
        this instance's route), in this instance's direction. One line naming the file for an unknown fork or
        route."""
        if not self.forks:
            if route:
                raise ConfigError(f"route: the track has no forks, got {route}", path=self.source)
            return self
        want = dict(self.route)
        for k, r in (route or {}).items():
            fork = next((f for f in self.forks if f.name == k), None)
            if fork is None:
                raise ConfigError(f"route: no fork {k!r} on this track (forks: {', '.join(f.name for f in self.forks)})",
                                  path=self.source)
            if r not in fork.routes:
                raise ConfigError(f"route: fork {k!r} has no route {r!r} (routes: {', '.join(fork.routes)})",
                                  path=self.source)
            want[k] = r
        cache = self.meta["forked"].setdefault("oriented", {})
        key = (_key(want), self.direction)
        if key not in cache:
            cache[key] = self.meta["forked"]["variants"][_key(want)].oriented(self.direction)
        return cache[key]

    def parting(self, fork: str) -> float:
        """Metres from the split of `fork` (this instance's direction) until this instance's route is more
        than half a lane from every other route's centreline: where a car is committed to its route."""
        cache = self.meta["forked"].setdefault("parting", {})
        key = (_key(self.route), self.direction, fork)
        if key not in cache:
            name, a, b = next(sp for sp in self.fork_spans if sp[0] == fork)
            n = int(((b - a) % self.length) / 0.05)
            u = a + 0.05 * np.arange(n)
            px, py, _ = self.pose_at(u)
            far = np.ones(n, bool)
            for sib in self.siblings(fork):
                if sib.route[fork] == self.route[fork]:
                    continue
                step = max(1, round(0.05 / sib.ds))
                lx, ly = sib.x[::step], sib.y[::step]
                d = np.sqrt((px[:, None] - lx[None]) ** 2 + (py[:, None] - ly[None]) ** 2).min(1)
                far &= d > self.lane_width / 2
            cache[key] = float(0.05 * int(np.argmax(far))) if far.any() else float((b - a) % self.length)
        return cache[key]

    def options_at(self, s: float, lookahead: float) -> list[int]:
        """The driving tasks a car at arc length `s` can still take within `lookahead` m: its own zone there,
        and, where the split of a fork lies within `lookahead` ahead or the car is past it but not yet
        committed (`parting`), the first task of every route of that fork. Sorted task ids."""
        out = {self.zone_at(s)}
        if self.forks:
            fa = self.fork_ahead(s, lookahead)
            if fa is not None:
                name, a, _ = fa
                past = (float(s) - a) % self.length
                if past > self.length / 2 or past <= self.parting(name):  # ahead of the split, or not yet parted
                    f = next(f for f in self.forks if f.name == name)
                    out |= {f.first_zone(r, self.reversed) for r in f.routes}
        return sorted(out)

    def route_map(self) -> list[dict]:
        """The forks in this instance's driving order, for a decision engine (`hmt_core.decision`):
        ``[{"name", "routes": {route: {"task": first task id, "side": left | right | middle}}}]``."""
        out = []
        for name, _, _ in self.fork_spans:
            f = next(f for f in self.forks if f.name == name)
            side = self.route_side(name)
            out.append({"name": name, "routes": {r: {"task": f.first_zone(r, self.reversed), "side": side[r]}
                                                 for r in f.routes}})
        return out

    def named_segments(self) -> dict[str, str | None]:
        """Segment name -> the route it is on (None: the main loop), for a decision engine's destinations."""
        out: dict[str, str | None] = {}
        for it in self.meta.get("forked", {}).get("items", self.segments):
            for seg in (sum(it.routes.values(), []) if isinstance(it, Fork) else [it]):
                if seg.name:
                    out[seg.name] = seg.route
        return out

    def siblings(self, fork: str) -> list[Track]:
        """This instance with each route of `fork` (the other forks' routes as they are), in its direction."""
        f = next(f for f in self.forks if f.name == fork)
        return [self.variant({fork: r}) for r in f.routes]

    def fork_ahead(self, s: float, within: float) -> tuple[str, float, float] | None:
        """The fork whose split lies within `within` m ahead of arc length `s` or that `s` is inside of:
        (name, split s, rejoin s) in this instance's direction; None if there is none."""
        u = float(s) % self.length
        for name, a, b in self.fork_spans:
            ahead = (a - u) % self.length
            if ahead <= within or a <= u <= b:
                return name, a, b
        return None

    def route_side(self, fork: str) -> dict[str, str]:
        """Route name -> 'left' | 'right' (| 'middle') as a driver sees them at the split of `fork`, in this
        instance's direction: ordered by their lateral offset where they are furthest apart."""
        sib = self.siblings(fork)
        spans = {v.route[fork]: next(sp for sp in v.fork_spans if sp[0] == fork) for v in sib}
        ref = sib[0]
        a = spans[ref.route[fork]][1]
        hx, hy, hh = (float(q) for q in ref.pose_at(a))
        lat = {}
        for v in sib:
            va, vb = spans[v.route[fork]][1:]
            mid = va + 0.5 * ((vb - va) % v.length)
            x, y, _ = (float(q) for q in v.pose_at(mid))
            lat[v.route[fork]] = -(x - hx) * math.sin(hh) + (y - hy) * math.cos(hh)
        order = sorted(lat, key=lambda r: -lat[r])
        names = ["left"] + ["middle"] * (len(order) - 2) + ["right"]
        return dict(zip(order, names))

    # --- construction --------------------------------------------------------------------------
    @staticmethod
    def _integrate(segments, pose0):
        """Start pose of every segment and the end pose of the loop."""
        x, y, h = pose0
        starts = []
        for seg in segments:
            starts.append((x, y, h))
            if seg.radius is None:
                x, y = x + seg.length * math.cos(h), y + seg.length * math.sin(h)
            else:
                k = seg.curvature
                h2 = h + seg.angle
                x, y = x + (math.sin(h2) - math.sin(h)) / k, y - (math.cos(h2) - math.cos(h)) / k
                h = h2
        return starts, (x, y, h)

    @classmethod
    def _build(cls, name, source, lane, spacing, cone_r, cone_h, colors, pattern, segments, pose0, err, tol):
        starts, end = cls._integrate(segments, pose0)
        gap = math.hypot(end[0] - pose0[0], end[1] - pose0[1])
        dh = math.degrees((end[2] - pose0[2] + math.pi) % (2 * math.pi) - math.pi)
        turning = math.degrees(sum(sg.angle for sg in segments))
        if gap > tol or abs(dh) > 1.0:
            raise err(f"track does not close: the last segment ends {gap:.3f} m from the start "
                      f"(heading off by {dh:.1f} deg; tolerance {tol} m, 1 deg)")
        if abs(abs(turning) - 360.0) > 1.0:
            raise err(f"track intersects itself: its segments turn {turning:.0f} deg in all "
                      "(a simple loop turns +-360 deg)")
        length = sum(sg.length for sg in segments)
        n = max(16, math.ceil(length / SAMPLE_DS))
        s = np.arange(n) * (length / n)
        bounds = np.cumsum([0.0] + [sg.length for sg in segments])
        idx = np.clip(np.searchsorted(bounds, s, side="right") - 1, 0, len(segments) - 1)
        x = np.empty(n)
        y = np.empty(n)
        hd = np.empty(n)
        kap = np.empty(n)
        zone = np.empty(n, dtype=np.int64)
        cuts = np.searchsorted(idx, np.arange(len(segments) + 1), side="left")  # idx ascends with s
        for j, seg in enumerate(segments):
            m = slice(cuts[j], cuts[j + 1])
            u = s[m] - bounds[j]
            sx, sy, sh = starts[j]
            if seg.radius is None:
                x[m], y[m], hd[m] = sx + u * math.cos(sh), sy + u * math.sin(sh), sh
            else:
                k = seg.curvature
                h2 = sh + k * u
                x[m], y[m], hd[m] = sx + (np.sin(h2) - math.sin(sh)) / k, sy - (np.cos(h2) - math.cos(sh)) / k, h2
            kap[m] = seg.curvature
            zone[m] = seg.zone
        hd = (hd + math.pi) % (2 * math.pi) - math.pi
        t = cls(name=str(name), source=source, lane_width=lane, cone_spacing=spacing, cone_radius=cone_r,
                cone_height=cone_h, cone_colors=colors, segments=segments, length=length, direction="ccw",
                s=s, x=x, y=y, heading=hd, curvature=kap, zone=zone, cones=np.zeros((0, 2)),
                cone_shade=np.zeros(0, np.int64), cone_side=np.zeros(0, np.int64))
        t._check_self_clearance(err)
        t.direction = "ccw" if t.signed_area() > 0 else "cw"
        t.cones, t.cone_shade, t.cone_side = t._place_cones(pattern)
        t.meta = {"pattern": pattern, "segment_bounds": bounds}
        return t

    def _check_self_clearance(self, err) -> None:
        """Refuse a centreline that crosses itself or whose lane runs into another part of the lane.

        The closest pair of samples (every ~5 cm) more than half a lane's circumference apart along
        the track, found with a uniform grid of cells one clearance wide: only samples in the same or
        adjacent cells can be closer than the clearance, so the work is linear in the track's length
        (for a track that does not fold onto itself) and memory is bounded by `_PAIR_BUDGET` pairs."""
        step = max(1, round(0.05 / (self.length / len(self.s))))
        px, py, ps = self.x[::step], self.y[::step], self.s[::step]
        need = self.lane_width + 2 * self.cone_radius
        min_sep = math.pi * self.lane_width  # arc length below which two samples are neighbours
        ds = self.length / len(ps)
        best = (np.inf, 0, 0)
        for i, j in _grid_pairs(px, py, need):
            d = np.hypot(px[i] - px[j], py[i] - py[j])
            sep = np.abs(ps[i] - ps[j])
            d[np.minimum(sep, self.length - sep) < min_sep] = np.inf
            k = int(np.argmin(d))
            if d[k] < best[0]:
                best = (float(d[k]), int(i[k]), int(j[k]))
                if best[0] < 2 * ds:  # a crossing: no need to look for a closer pair
                    break
        dmin, i, j = best
        if dmin >= need:
            return
        si, sj = sorted((ps[i], ps[j]))
        segs = [self.segment_at(si).index + 1, self.segment_at(sj).index + 1]
        at = f"({px[i]:.2f}, {py[i]:.2f}) m (segments {segs[0]} and {segs[1]})"
        if dmin < 2 * ds:
            raise err(f"track intersects itself near {at}")
        raise err(f"track runs into itself near {at}: its centreline passes {dmin:.2f} m from itself, "
                  f"less than the lane width plus a cone ({need:.2f} m), so the lanes overlap")

    def _place_cones(self, pattern):
        nx, ny = -np.sin(self.heading), np.cos(self.heading)
        cones, shade, side = [], [], []
        for sgn in (+1, -1):
            bx = np.append(self.x + sgn * nx * self.lane_width / 2, self.x[0] + sgn * nx[0] * self.lane_width / 2)
            by = np.append(self.y + sgn * ny * self.lane_width / 2, self.y[0] + sgn * ny[0] * self.lane_width / 2)
            cum = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(bx), np.diff(by)))])
            m = max(3, round(cum[-1] / self.cone_spacing))
            q = np.arange(m) * (cum[-1] / m)
            cones.append(np.stack([np.interp(q, cum, bx), np.interp(q, cum, by)], axis=1))
            if pattern == "side":
                shade.append(np.full(m, 0 if sgn > 0 else 1))
            else:
                shade.append(np.arange(m) % 2)
            side.append(np.full(m, sgn))
        return np.concatenate(cones), np.concatenate(shade).astype(np.int64), np.concatenate(side).astype(np.int64)

    # --- direction -----------------------------------------------------------------------------
    def signed_area(self) -> float:
        """Shoelace area of the centreline in this instance's travel order (> 0: counter-clockwise)."""
        return 0.5 * float(np.sum(self.x * np.roll(self.y, -1) - np.roll(self.x, -1) * self.y))

    def oriented(self, direction: str) -> Track:
        """This track (same cones, same start line) driven `direction` ('cw' or 'ccw')."""
        if direction not in DIRECTIONS:
            raise ConfigError(f"direction must be one of {DIRECTIONS}, got {direction!r}")
        if direction == self.direction:
            return self
        j = (-np.arange(len(self.s))) % len(self.s)  # sample at s' = length - s
        spans = [(n, (self.length - b) % self.length, (self.length - a) % self.length) for n, a, b in self.fork_spans]
        return replace(self, direction=direction, x=self.x[j], y=self.y[j],
                       heading=(self.heading[j] + math.pi + math.pi) % (2 * math.pi) - math.pi,
                       curvature=-self.curvature[j], zone=self.zone[j], reversed=not self.reversed,
                       fork_spans=sorted(spans, key=lambda sp: sp[1]))

    # --- queries -------------------------------------------------------------------------------
    @property
    def ds(self) -> float:
        return self.length / len(self.s)

    def _index(self, s) -> np.ndarray:
        return np.rint(np.asarray(s, dtype=np.float64) % self.length / self.ds).astype(np.int64) % len(self.s)

    def zone_at(self, s):
        """Zone id at arc length(s) `s` (wraps around the loop)."""
        z = self.zone[self._index(s)]
        return int(z) if np.ndim(z) == 0 else z

    def segment_at(self, s: float) -> Segment:
        """The file's segment at this instance's arc length `s`."""
        bounds = np.cumsum([0.0] + [sg.length for sg in self.segments])
        u = float(s) % self.length
        if self.reversed:
            u = (self.length - u) % self.length
        return self.segments[int(np.clip(np.searchsorted(bounds, u, side="right") - 1, 0, len(self.segments) - 1))]

    def pose_at(self, s):
        """(x, y, heading) of the centreline at arc length `s` (linear between samples)."""
        u = np.asarray(s, dtype=np.float64) % self.length / self.ds
        i0 = np.floor(u).astype(np.int64) % len(self.s)
        i1 = (i0 + 1) % len(self.s)
        f = u - np.floor(u)
        x = self.x[i0] + f * (self.x[i1] - self.x[i0])
        y = self.y[i0] + f * (self.y[i1] - self.y[i0])
        dh = (self.heading[i1] - self.heading[i0] + math.pi) % (2 * math.pi) - math.pi
        return x, y, self.heading[i0] + f * dh

    def sample(self, ds: float = 0.1) -> dict[str, np.ndarray]:
        """Centreline every `ds` metres: s, x, y, heading, curvature, zone."""
        s = np.arange(0.0, self.length, ds)
        i = self._index(s)
        return {"s": s, "x": self.x[i], "y": self.y[i], "heading": self.heading[i], "curvature": self.curvature[i],
                "zone": self.zone[i]}

    def project(self, x: float, y: float, s_hint: float | None = None, window: float = 3.0) -> tuple[float, float]:
        """A point -> (arc length s of its nearest centreline point, signed lateral offset, + = left).

        With `s_hint` only centreline within +-`window` m of the hint is searched (keeps a car on its
        own part of the track where other parts pass close by)."""
        n = len(self.s)
        if s_hint is None:
            idx = np.arange(n)
        else:
            c = round((s_hint % self.length) / self.ds)
            w = int(window / self.ds)
            idx = np.arange(c - w, c + w + 1) % n
        dx, dy = x - self.x[idx], y - self.y[idx]
        k = int(np.argmin(dx * dx + dy * dy))
        i = idx[k]
        h = self.heading[i]
        along = dx[k] * math.cos(h) + dy[k] * math.sin(h)
        lateral = -dx[k] * math.sin(h) + dy[k] * math.cos(h)
        return float((self.s[i] + along) % self.length), float(lateral)

    def zone_spans(self) -> list[tuple[float, float, int]]:
        """(s_start, s_end, zone) runs of equal zone from the start line to the finish, in this
        instance's direction (a zone that spans the start line appears as the first and last run)."""
        z = self.zone
        cuts = np.concatenate([[0], np.flatnonzero(np.diff(z)) + 1, [len(z)]])
        return [(float(a * self.ds), float(b * self.ds), int(z[a])) for a, b in itertools.pairwise(cuts)]

    def zone_lengths(self) -> dict[int, float]:
        """Metres of centreline per zone."""
        ids, counts = np.unique(self.zone, return_counts=True)
        return {int(i): float(c * self.ds) for i, c in zip(ids, counts)}

    def bounds(self, margin: float = 2.0) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the cones plus a margin."""
        return (float(self.cones[:, 0].min() - margin), float(self.cones[:, 1].min() - margin),
                float(self.cones[:, 0].max() + margin), float(self.cones[:, 1].max() + margin))
