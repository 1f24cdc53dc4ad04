"""One `hmt` command: every verb listed by `hmt --help` with one line, each verb the same Hydra app as
`python -m hmt_core.<verb>`, with the verb as Hydra's job name (log files are `<verb>.log`)."""
import subprocess
import sys
from pathlib import Path

import pytest

from hmt_core.apps.cli import VERBS, usage

HMT = str(Path(sys.executable).with_name("hmt"))


def test_help_lists_every_verb_with_one_line():
    r = subprocess.run([HMT, "--help"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == usage()
    listed = [line.split()[0] for line in r.stdout.splitlines() if line.startswith("  ")]
    assert listed == list(VERBS)
    assert set(VERBS) >= {"train", "sim", "edit", "evaluate", "drive", "demo", "summary", "runs", "laplog"}


def test_an_unknown_verb_is_one_error_line():
    r = subprocess.run([HMT, "trian", "model=mcn"], capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [r.stderr.strip()]
    assert r.stderr.startswith("error: unknown verb 'trian'") and "train" in r.stderr


def _job_name(cmd: list[str], cwd) -> str:
    r = subprocess.run([*cmd, "--cfg", "hydra"], capture_output=True, text=True, cwd=cwd)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    return lines[lines.index("  job:") + 1].split(":", 1)[1].strip()


@pytest.mark.parametrize("verb", list(VERBS))
def test_verb_and_module_are_the_same_app_named_after_the_verb(verb, tmp_path):
    extra = ["check"] if verb == "laplog" else []
    assert _job_name([HMT, verb, *extra], tmp_path) == verb
    assert _job_name([sys.executable, "-m", f"hmt_core.{verb}", *extra], tmp_path) == verb


def test_hmt_summary_prints_the_models_table(tmp_path):
    r = subprocess.run([HMT, "summary", "model=srn_zone1"], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "total parameters" in r.stdout
    assert list(tmp_path.iterdir()) == []  # nothing written into the current folder (no summary.log)


def test_laplog_without_its_action_says_how_to_call_it():
    r = subprocess.run([HMT, "laplog", "files=[a.h5]"], capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.strip() == "usage: hmt laplog check files=[a.h5,b.h5] [repair=false] [keep_original=true]"
