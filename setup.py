"""Package layout that pyproject.toml cannot express: the top-level problems/ folder (fixed
by the design card) ships inside the wheel as rcmctl/_problems, so bundled names such as
`--problem panda` resolve from an installed wheel too. Everything else, package data
included, is in pyproject.toml."""

from setuptools import find_packages, setup

setup(
    packages=[*find_packages(include=["rcmctl*", "perception*"]), "rcmctl._problems"],
    package_dir={"rcmctl._problems": "problems"},
)
