"""The wheels hold every subpackage and config: hmt-core and the zoo plugin are built as wheels, installed
into a fresh virtual environment, and `hmt --help` and `hmt summary model=mcn` run from outside the
checkout. The third-party dependencies (torch, hydra, ...) are lent from this interpreter's site-packages
by a .pth line, which adds the folder to sys.path without running its .pth files: this checkout's
editable install stays invisible, so hmt_core can only come from the wheel."""
import json
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def fresh_env(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("wheel")
    wheels = tmp / "wheels"
    for src in (ROOT, ROOT / "plugins" / "hmt_zoo"):
        subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                        "-w", str(wheels), str(src)], check=True, capture_output=True, cwd=tmp)
    env_dir = tmp / "venv"
    venv.create(env_dir, with_pip=False)
    py = env_dir / "bin" / "python"
    site = Path(subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               check=True, capture_output=True, text=True).stdout.strip())
    (site / "lent_dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "-q", "--no-deps",
                    *map(str, sorted(wheels.glob("*.whl")))], check=True, capture_output=True, cwd=tmp)
    return env_dir, tmp / "elsewhere"


def _run(env_dir: Path, cwd: Path, *args: str) -> subprocess.CompletedProcess:
    cwd.mkdir(exist_ok=True)
    return subprocess.run([str(env_dir / "bin" / args[0]), *args[1:]], cwd=cwd, capture_output=True, text=True,
                          env={"PATH": f"{env_dir / 'bin'}:/usr/bin:/bin", "HOME": str(cwd)})


def test_the_wheel_holds_every_subpackage(fresh_env):
    env_dir, cwd = fresh_env
    code = ("import hmt_core, json, pkgutil; print(json.dumps([hmt_core.__file__, "
            "sorted(m.name for m in pkgutil.walk_packages(hmt_core.__path__, 'hmt_core.') if m.ispkg)]))")
    r = _run(env_dir, cwd, "python", "-c", code)
    assert r.returncode == 0, r.stderr
    where, pkgs = json.loads(r.stdout)
    assert str(env_dir) in where and str(ROOT) not in where
    here = sorted(f"hmt_core.{p.parent.relative_to(ROOT / 'hmt_core')}".replace("/", ".")
                  for p in (ROOT / "hmt_core").rglob("__init__.py") if p.parent != ROOT / "hmt_core")
    assert [p for p in pkgs if p != "hmt_core.conf"] == here
    assert "hmt_core.conf" in pkgs


def test_hmt_help_lists_every_verb_from_the_wheel(fresh_env):
    env_dir, cwd = fresh_env
    r = _run(env_dir, cwd, "hmt", "--help")
    assert r.returncode == 0, r.stderr
    for verb in ("demo", "sim", "edit", "train", "evaluate", "drive", "summary", "runs", "efficiency", "laplog"):
        assert any(line.split()[:1] == [verb] for line in r.stdout.splitlines()), (verb, r.stdout)


def test_hmt_summary_runs_from_the_wheel(fresh_env):
    env_dir, cwd = fresh_env
    r = _run(env_dir, cwd, "hmt", "summary", "model=mcn")
    assert r.returncode == 0, r.stderr
    assert "total parameters" in r.stdout and "MACs per live step" in r.stdout
    assert not list(cwd.glob("*.log"))  # the summary app logs to stdout, not to a file in the current folder


# import name -> distribution name, for the third-party modules the car's path imports
DISTS = {"cv2": "opencv-python-headless", "serial": "pyserial", "yaml": "pyyaml", "hydra": "hydra-core"}
CAR_PATH = ["hmt_core.apps.cli", "hmt_core.apps.drive", "hmt_core.drive", "hmt_core.export.runtime", "hmt_core.sim",
            "hmt_core.data.preprocess", "hmt_core.data.laplog", "hmt_core.config", "hmt_core.tasks"]


def test_a_car_install_has_what_the_car_path_imports_and_no_torch(fresh_env):
    """`pip install hmt-core[car]` (the wheel's own metadata: the base requirements and the car extra)
    holds every third-party package that the modules `hmt drive pilot=<bundle>` runs import, and none of
    torch, MLflow or the plotting stack. The torch side is reached from `drive.pilots` only, behind a
    guarded import (a checkpoint pilot), and is left out of the walk."""
    import grimp
    from email.parser import Parser
    from zipfile import ZipFile

    from packaging.requirements import Requirement

    env_dir, _ = fresh_env
    (wheel,) = (env_dir.parent / "wheels").glob("hmt_core-*.whl")
    with ZipFile(wheel) as z:
        meta = Parser().parsestr(z.read(next(n for n in z.namelist() if n.endswith(".dist-info/METADATA"))).decode())
    car = set()
    for line in meta.get_all("Requires-Dist"):
        req = Requirement(line)
        if req.marker is None or req.marker.evaluate({"extra": "car"}):
            car.add(req.name.lower())
    assert not car & {"torch", "mlflow", "safetensors", "matplotlib", "onnx"}, car
    assert "onnxruntime" in car and "cobs" in car

    g = grimp.build_graph("hmt_core", include_external_packages=True)
    todo = [m for m in g.modules if any(m == s or m.startswith(s + ".") for s in CAR_PATH)]
    seen, external = set(), set()
    while todo:
        m = todo.pop()
        if m in seen:
            continue
        seen.add(m)
        for d in g.find_modules_directly_imported_by(m):
            if d.startswith("hmt_core"):
                if not (m == "hmt_core.drive.pilots" and d.startswith("hmt_core.models")):
                    todo.append(d)
            elif d.split(".")[0] not in sys.stdlib_module_names:
                external.add(d.split(".")[0])
    assert "hmt_core.models.builder" not in seen and not any(m.startswith("hmt_core.train") for m in seen)
    needed = {DISTS.get(x, x).lower() for x in external}
    assert needed <= car, f"the car path imports {sorted(needed - car)}, which hmt-core[car] does not install"
