"""Which packages the distribution holds; everything else about it is in pyproject.toml.

pyproject.toml cannot say "the packages found in the tree, plus compose/ installed as
`flowfl.compose`", so the package list is made here: the code packages as found, and the run
configs of the top-level compose/ folder (their one source) shipped inside the flowfl package,
so that an installed flowfl finds them without a source tree (`flowfl.config.find_config`).
`tools/` (benchmarks, report scripts, the layer check) is not installed: it is run from the source
tree (`python -m tools.NAME`), so an installed flowfl adds no top-level `tools` package.
"""

from setuptools import find_packages, setup

setup(
    packages=[*find_packages(include=["flowfl", "flowfl.*", "world", "world.*", "agent", "agent.*"]),
              "flowfl.compose"],
    package_dir={"flowfl.compose": "compose"},
    package_data={"flowfl.compose": ["*.toml"]},
)
