"""Package metadata for mtr_kinematic.

Two ways to install (see docs/upstream.md):

- the full, tested stack on Python 3.11: ``bash scripts/setup_env.sh`` installs requirements/lock.txt
  with ``pip install --no-deps`` (exact pins; the lock is the reference, not the ranges below);
- into an existing environment, e.g. an MTR checkout's (Python 3.8-3.12, the torch already there):
  ``pip install -e .`` installs only the plugin path's dependencies (torch, numpy, easydict, pyyaml);
  the extras add what other parts import when they are used:
  ``[train]`` tqdm, tensorboardX (engine, launchers); ``[viz]`` matplotlib (demo, dataset statistics);
  ``[waymo]`` TensorFlow 2.13 + the Waymo package (official metrics, submissions, synthetic data;
  Python 3.8-3.11); ``[test]`` pytest, hypothesis, vermin, threadpoolctl.

The oldest torch the plugin path (kinematics, heads, registration, config) is kept to is 1.10.
"""

from setuptools import find_packages, setup

setup(
    name="mtr_kinematic",
    version="0.1.0",
    description="Stochastic kinematic motion-decoder heads for the Motion Transformer (MTR)",
    packages=find_packages(include=["mtr_kinematic", "mtr_kinematic.*"]),
    package_data={"mtr_kinematic.patches": ["series/*.patch"]},
    include_package_data=False,
    python_requires=">=3.8",
    install_requires=[
        "torch>=1.10",
        "numpy>=1.19",
        "easydict",
        "pyyaml>=5.1",
    ],
    extras_require={
        "train": ["tqdm", "tensorboardX"],
        "viz": ["matplotlib"],
        "waymo": ["tensorflow-cpu==2.13.1", "waymo-open-dataset-tf-2-12-0==1.6.7", "protobuf>=4.25,<4.26"],
        "test": ["pytest", "hypothesis", "vermin", "threadpoolctl"],
    },
    entry_points={"console_scripts": ["mtr-kinematic-patches=mtr_kinematic.patches.__main__:main"]},
    classifiers=[
        "Programming Language :: Python :: 3.8",
        "Programming Language :: Python :: 3.9",
        "Programming Language :: Python :: 3.10",
        "Programming Language :: Python :: 3.11",
        "Programming Language :: Python :: 3.12",
    ],
)
