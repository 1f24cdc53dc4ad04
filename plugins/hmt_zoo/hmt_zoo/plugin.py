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
