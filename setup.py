"""Package discovery: every package under occgen/, found rather than listed by hand, plus the two
top-level folders that pyproject.toml's package-dir maps into it (cli/ as occgen.cli, schemas/ as
occgen.schemas).  Everything else is in pyproject.toml."""

from setuptools import find_packages, setup

setup(packages=find_packages(include=["occgen", "occgen.*"]) + ["occgen.cli", "occgen.schemas"])
