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
