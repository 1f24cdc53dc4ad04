"""A sixth driving task, its servant, and how a procedural track draws it. This file is the whole integration: three hooks."""
from importlib.resources import files

from hmt_core import DrivingTask, hookimpl


@hookimpl
def hmt_driving_tasks():
    # id 6: the zone label the editor writes for hairpin frames; the MCN grows a sixth class.
    return [DrivingTask(id=6, name="hairpin", throttle=0.30, color="tab:brown", servant="srn_hairpin")]


@hookimpl
def hmt_config_dirs():
    # conf/model/srn_hairpin.yaml becomes `model=srn_hairpin` for every hmt app.
    return [str(files("hmt_example_hairpin.conf"))]


def _hairpin(rng, limits):
    # a light-bulb hairpin: a short flick against the turn, a tight bulb of 220-250 deg, the flick again;
    # 180 deg in all, so the road comes back beside itself
    lo, hi = limits["min_radius"], limits["max_radius"]
    bulb = min(max(float(rng.uniform(1.3, 1.6)), lo, 0.6 * limits["lane_width"] + limits["cone_radius"] + 0.4), hi)
    flick = min(max(float(rng.uniform(2.0, 3.0)), lo), hi)
    a = float(rng.uniform(20.0, 35.0))
    return [{"arc": {"radius": flick, "angle_deg": -a}}, {"arc": {"radius": bulb, "angle_deg": 180.0 + 2 * a}},
            {"arc": {"radius": flick, "angle_deg": -a}}]


@hookimpl
def hmt_segment_generators():
    # how `hmt sim generate` draws a hairpin on a procedural track
    return {"hairpin": _hairpin}
