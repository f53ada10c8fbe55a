"""Package discovery: every package under occgen/ (the CLI, occgen.cli, among them), found rather
than listed by hand.  Everything else is in pyproject.toml."""

from setuptools import find_packages, setup

setup(packages=find_packages(include=["occgen", "occgen.*"]))
