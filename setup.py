"""Ships the config tree ``conf/`` inside the package, as ``placechange_jax/conf`` (package
data), so that a wheel or a non-editable ``pip install .`` runs the apps from any folder
(``apps/hydra_app.py`` finds it there, or beside the package in a checkout). Everything else
about the package is in ``pyproject.toml``; ``tests/test_install.py`` builds the wheel."""

from setuptools import find_packages, setup

setup(
    packages=[*find_packages(include=["placechange_jax*"]), "placechange_jax.conf"],
    package_dir={"placechange_jax.conf": "conf"},
    package_data={"placechange_jax.conf": ["*.yaml", "**/*.yaml"]},
)
