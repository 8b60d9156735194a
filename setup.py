"""Package discovery only; all metadata lives in pyproject.toml.

The built-in plugins sit in the top-level ``plugins/`` folder (DESIGN.md section 2) but
install as the ``mlmd_plugins`` package, so that no generic top-level name is claimed.
"""

from setuptools import find_packages, setup

plugin_packages = ["mlmd_plugins"] + [f"mlmd_plugins.{p}" for p in find_packages("plugins")]

setup(
    packages=[*find_packages(include=["mlmd", "mlmd.*"]), *plugin_packages, "mlmd_cell_configs"],
    package_dir={"mlmd_plugins": "plugins", "mlmd_cell_configs": "cell_configs"},
)
