"""The one thing pyproject.toml cannot say: the repository's top-level ``models/`` folder goes into
the package as ``uwbposed.models``, so a wheel carries the default model and its card, and an
editable install finds the checkout's own (``uwbposed.model.DEFAULT_MODEL``)."""

from setuptools import find_packages, setup

setup(
    packages=[*find_packages(include=["uwbposed*"]), "uwbposed.models"],
    package_dir={"uwbposed.models": "models"},
)
