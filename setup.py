"""Maps the layer folders (protocol/, common/, edge/, cloud/, deploy/, benchmarks/) to the
`selfdreamer.*` namespace, so that nothing called plain `common` or `protocol` is installed."""
from setuptools import find_packages, setup

LAYERS = ("protocol", "common", "edge", "cloud", "deploy", "benchmarks")

packages, package_dir = [], {}
for layer in LAYERS:
    package_dir[f"selfdreamer.{layer}"] = layer
    packages.append(f"selfdreamer.{layer}")
    packages += [f"selfdreamer.{layer}.{sub}" for sub in find_packages(layer)]

setup(
    packages=packages,
    package_dir=package_dir,
    package_data={"selfdreamer.deploy": ["*.yaml", "*.json5", "Dockerfile", "static/*", "static/vendor/*"],
                  "selfdreamer.protocol": ["README.md"]},
    include_package_data=True,
)
