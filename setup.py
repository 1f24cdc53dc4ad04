"""Package discovery only (the rest is pyproject.toml): every ``hmt_core.*`` package is found, so none can
be dropped from the wheel by a hand-kept list, plus ``conf/`` shipped as ``hmt_core.conf`` (a folder
mapping that pyproject's ``packages.find`` cannot express)."""
from setuptools import find_packages, setup

setup(packages=[*find_packages(include=["hmt_core", "hmt_core.*"]), "hmt_core.conf"])
