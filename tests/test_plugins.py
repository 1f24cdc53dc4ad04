"""Plugin manager: the zoo through the same hooks as a third party, duplicates, filtering, and the
example plugin growing the task registry and the MCN when installed."""
import json
import os
import subprocess
import sys
import types
from pathlib import Path

import pytest

from hmt_core import hookimpl
from hmt_core.errors import ConfigError
from hmt_core.plugins import HmtPluginManager
from hmt_core.models.builder import layer_ops
from hmt_core.tasks import DrivingTask, get_tasks

ROOT = Path(__file__).resolve().parents[1]


def test_zoo_registers_the_papers_five_tasks():
    pm = HmtPluginManager("zoo")
    tasks = get_tasks(pm)
    assert [t.name for t in tasks] == ["straightaway", "swerve", "tight_turn", "gradual_turn", "chicane"]
    assert tasks.ids == [1, 2, 3, 4, 5]
    assert [t.servant for t in tasks] == [f"srn_zone{i}" for i in range(1, 6)]
    assert set(layer_ops(pm)) >= {"conv2d", "linear", "rnn", "flatten", "dropout", "maxpool", "avgpool",
                                   "batchnorm", "concat"}
    assert any(Path(d).name == "conf" and (Path(d) / "model" / "mcn.yaml").exists() for d in pm.config_dirs())


def _plugin(**hooks):
    mod = types.SimpleNamespace()
    for name, fn in hooks.items():
        setattr(mod, name, hookimpl(fn))
    return mod


def test_duplicate_task_names_both_plugins():
    pm = HmtPluginManager("zoo")
    pm.register(_plugin(hmt_driving_tasks=lambda: [DrivingTask(3, "drift", 0.5, "k", "srn_zone1")]), "rival")
    with pytest.raises(ConfigError) as e:
        get_tasks(pm)
    assert "id 3" in str(e.value) and "'zoo'" in str(e.value) and "'rival'" in str(e.value)


def test_duplicate_layer_op_names_both_plugins():
    pm = HmtPluginManager("zoo")
    pm.register(_plugin(hmt_layer_ops=lambda: {"conv2d": object}), "myops")
    with pytest.raises(ConfigError) as e:
        layer_ops(pm)
    assert "'conv2d'" in str(e.value) and "'core'" in str(e.value) and "'myops'" in str(e.value)


def test_a_misspelled_hook_is_an_error_naming_the_plugin():
    pm = HmtPluginManager("zoo")
    with pytest.raises(ConfigError) as e:
        pm.register(_plugin(hmt_driving_task=lambda: []), "typo")
    msg = str(e.value)
    assert msg.splitlines() == [msg]
    assert "'typo'" in msg and "hmt_driving_task" in msg and "hmt_driving_tasks" in msg
    assert "typo" not in pm.names  # not left half-registered
    assert len(get_tasks(pm)) == 5


def test_filtering_by_selection_and_env():
    assert "zoo" not in HmtPluginManager("-zoo").names
    assert len(get_tasks(HmtPluginManager("-zoo"))) == 0
    with pytest.raises(ConfigError, match="not installed"):
        HmtPluginManager("zoo,nosuchplugin")
    code = "from hmt_core.tasks import get_tasks; print(len(get_tasks()))"
    env = {**os.environ, "HMT_PLUGINS": "-zoo"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "0"


def test_plugins_config_key_filters(tmp_path):
    r = subprocess.run([sys.executable, "-m", "hmt_core.summary", "model=mcn", "plugins=-zoo"],
                       capture_output=True, text=True, cwd=tmp_path)
    # `plugins=-zoo` acts before Hydra builds its search path: the zoo's model YAML is not found
    assert r.returncode == 2 and r.stderr.startswith("error: model=mcn: no such option of config group 'model'")
    r = subprocess.run([sys.executable, "-m", "hmt_core.summary", "model=mcn", "plugins=zoo"],
                       capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0 and "total parameters: 51,665" in r.stdout


PROBE = """
import json
from hmt_core.tasks import get_tasks
from hmt_core.models.builder import build_model
t = get_tasks()
print(json.dumps({"tasks": [x.name for x in t], "mcn_out": build_model("mcn").n_tasks,
                  "hairpin_history": build_model(t.by_name("hairpin").servant).history if "hairpin" in [x.name for x in t] else None}))
"""


def test_example_plugin_installed_grows_registry_and_mcn(tmp_path):
    """Install the example plugin the way a third party's is installed (pip, entry points), into a
    private target folder; with it on the path the registry and the MCN grow by one, without it not."""
    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
                    "--target", str(target), str(ROOT / "plugins" / "hmt_example_hairpin")],
                   check=True, capture_output=True)
    env = dict(os.environ)
    env.pop("HMT_PLUGINS", None)
    without = json.loads(subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True,
                                        text=True, check=True).stdout)
    env["PYTHONPATH"] = str(target) + os.pathsep + env.get("PYTHONPATH", "")
    with_ = json.loads(subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True,
                                      text=True, check=True).stdout)
    assert with_["tasks"] == without["tasks"] + ["hairpin"]
    assert with_["mcn_out"] == without["mcn_out"] + 1 == 6
    assert with_["hairpin_history"] == 30
    env["HMT_PLUGINS"] = "-hairpin"
    filtered = json.loads(subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True,
                                         text=True, check=True).stdout)
    assert filtered == without


def test_the_public_api_resolves_and_import_hmt_core_stays_light():
    code = ("import sys, hmt_core; light = 'torch' not in sys.modules; "
            "missing = [n for n in hmt_core.__all__ if getattr(hmt_core, n, None) is None]; print(light, missing)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert r.stdout.split() == ["True", "[]"]


def test_bundled_plugins_use_only_the_public_api():
    for plugin in sorted((ROOT / "plugins").glob("*/*/plugin.py")):
        imports = [line for line in plugin.read_text().splitlines() if "hmt_core" in line and "import" in line]
        assert imports and all(line.startswith("from hmt_core import ") for line in imports), (plugin, imports)
