"""The one thing pyproject.toml cannot say: the repository's top-level ``models/`` folder goes into
the package as ``uwbposed.models``, so a wheel carries the default model and its card. A checkout,
or an editable install of one, uses ``models/`` where it is (``uwbposed.model.DEFAULT_MODEL``)."""

from setuptools import find_namespace_packages, setup

setup(
    packages=[*find_namespace_packages(include=["uwbposed*"]), "uwbposed.models"],
    package_dir={"uwbposed.models": "models"},
)
