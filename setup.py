"""Package discovery for setuptools (the project's metadata is in pyproject.toml).

Every package under ``nerfkern/`` is found by ``find_packages``, so a new sub-package cannot be
left out of a wheel. Two folders outside ``nerfkern/`` are installed inside it, under the
mapping in pyproject.toml's ``[tool.setuptools.package-dir]``: ``kernels/`` as
``nerfkern.kernels`` and ``bench/`` as ``nerfkern.bench`` (with any sub-packages). Nothing is
installed as a top-level package but ``nerfkern``: not ``tests``, not ``bench``, and not
``kernels`` (another distribution on PyPI has that name, and a second module name for the same
file would make Warp compile its kernels twice).
"""

from setuptools import find_packages, setup

MAPPED = {"nerfkern.kernels": "kernels", "nerfkern.bench": "bench"}


def packages() -> list[str]:
    found = find_packages(include=["nerfkern", "nerfkern.*"])
    for package, folder in MAPPED.items():
        found += [package] + [f"{package}.{sub}" for sub in find_packages(folder)]
    return sorted(found)


setup(packages=packages())
