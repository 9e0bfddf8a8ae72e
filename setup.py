"""Package metadata for mtr_kinematic (Python 3.11).

The supported environment is pinned in requirements/lock.txt and installed with
``bash scripts/setup_env.sh`` (``pip install --no-deps``); the ranges below only document
what the package imports.
"""
from setuptools import find_packages, setup

setup(
    name="mtr_kinematic",
    version="0.1.0",
    description="Stochastic kinematic motion-decoder heads for the Motion Transformer (MTR)",
    packages=find_packages(include=["mtr_kinematic", "mtr_kinematic.*"]),
    python_requires=">=3.11,<3.12",
    install_requires=[
        "torch>=2.1",
        "numpy>=1.24,<2",
        "easydict",
        "pyyaml",
        "tqdm",
        "tensorboardX",
        "matplotlib",
    ],
    extras_require={
        "waymo": ["tensorflow-cpu==2.13.1", "waymo-open-dataset-tf-2-12-0==1.6.7", "protobuf>=4.25,<4.26"],
        "test": ["pytest", "hypothesis"],
    },
)
