"""The paper's five driving tasks (its five-zone track) and where their networks' YAML lives.

Throttles are the per-zone speeds the car drives at: fast on straightaways, slow in the chicane and
the tight turns (the paper's test-drive video).
"""
from importlib.resources import files

from hmt_core import DrivingTask, hookimpl


@hookimpl
def hmt_driving_tasks():
    return [
        DrivingTask(id=1, name="straightaway", throttle=0.70, color="tab:blue", servant="srn_zone1"),
        DrivingTask(id=2, name="swerve", throttle=0.50, color="tab:orange", servant="srn_zone2"),
        DrivingTask(id=3, name="tight_turn", throttle=0.40, color="tab:red", servant="srn_zone3"),
        DrivingTask(id=4, name="gradual_turn", throttle=0.55, color="tab:green", servant="srn_zone4"),
        DrivingTask(id=5, name="chicane", throttle=0.40, color="tab:purple", servant="srn_zone5"),
    ]


@hookimpl
def hmt_config_dirs():
    return [str(files("hmt_zoo.conf"))]


# --- how `hmt sim generate` draws each zone (hook hmt_segment_generators; docs/tracks.md) ----------------
# Every generator draws from the seeded `rng` only and keeps within `limits` (the lane, the radii the car
# can turn). Ranges are those of the bundled five-zone track, widened; a generated set's `ranges` narrows or
# moves them per task (`limits["ranges"]`: {key: (low, high)}, the keys read below).


def _span(limits, key, lo, hi):
    """The task's [low, high] for `key`: the set's `ranges` where it gives one, else (lo, hi)."""
    return tuple(limits["ranges"].get(key, (lo, hi)))


def _radius(rng, limits, lo, hi, floor=0.0):
    """A radius in [lo, hi] (or the set's `ranges` radius), at least `floor`, clipped to what the track allows."""
    lo, hi = _span(limits, "radius", lo, hi)
    lo = min(max(lo, floor, limits["min_radius"]), limits["max_radius"])
    hi = min(max(hi, lo), limits["max_radius"])
    return float(rng.uniform(lo, hi))


def _straightaway(rng, limits):
    lo, hi = _span(limits, "length", *limits["straight"])
    return [{"straight": float(rng.uniform(lo, hi))}]


def _swerve(rng, limits):
    # an S: out to one side and back onto the original heading, offset sideways by 2 r (1 - cos a)
    r = _radius(rng, limits, 1.5, 2.6)
    a = float(rng.uniform(*_span(limits, "angle_deg", 25.0, 45.0))) * (1 if rng.random() < 0.5 else -1)
    return [{"arc": {"radius": r, "angle_deg": -a}}, {"arc": {"radius": r, "angle_deg": a}}]


def _tight_turn(rng, limits):
    # a U-turn; the radius leaves the lanes before and after it apart (whatever the set's ranges ask)
    apart = 0.6 * limits["lane_width"] + limits["cone_radius"] + 0.4
    r = _radius(rng, limits, max(1.4, apart), 1.9, floor=apart)
    return [{"arc": {"radius": r, "angle_deg": float(rng.uniform(*_span(limits, "angle_deg", 150.0, 190.0)))}}]


def _gradual_turn(rng, limits):
    # a long, wide arc; as on the five-zone track it may turn against the loop
    r = _radius(rng, limits, 6.0, 11.0)
    sign = -1 if rng.random() < 0.5 else 1
    return [{"arc": {"radius": r, "angle_deg": sign * float(rng.uniform(*_span(limits, "angle_deg", 50.0, 95.0)))}}]


def _chicane(rng, limits):
    # an odd number (3, 5 or 7) of alternating tight arcs, turning 30-100 deg in all
    n = int(rng.choice([3, 5, 7]))
    r = _radius(rng, limits, 1.5, 2.0)
    inner = [float(rng.uniform(*_span(limits, "angle_deg", 35.0, 55.0))) * (-1) ** k for k in range(1, n - 1)]
    end = (float(rng.uniform(30.0, 100.0)) - sum(inner)) / 2
    return [{"arc": {"radius": r, "angle_deg": a}} for a in [end, *inner, end]]


@hookimpl
def hmt_segment_generators():
    return {"straightaway": _straightaway, "swerve": _swerve, "tight_turn": _tight_turn,
            "gradual_turn": _gradual_turn, "chicane": _chicane}
