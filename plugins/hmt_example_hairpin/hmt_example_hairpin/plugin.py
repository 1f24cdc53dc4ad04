"""A sixth driving task and its servant. This file is the whole integration: two hooks."""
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
