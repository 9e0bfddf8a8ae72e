"""mtr_kinematic: stochastic kinematic motion-decoder heads for the Motion Transformer (MTR).

Layout (data flows one way: kinematics <- heads <- backbone/plugin <- engine <- tools):

- :mod:`mtr_kinematic.kinematics`: Gaussian rollouts of F1-F4 and the DKM baselines (pure tensor math).
- :mod:`mtr_kinematic.heads`: the kinematic decoder adapter that produces MTR's 7-channel output.
- :mod:`mtr_kinematic.plugin`: registers the kinematic decoder into the portable and upstream registries.
- :mod:`mtr_kinematic.backbone`: a portable, pure-PyTorch MTR (encoder, decoder, model).
- :mod:`mtr_kinematic.config`: MTR-style YAML configs (``_BASE_CONFIG_``, ``--set``).
- :mod:`mtr_kinematic.data`: WOMD preprocessing, dataset, intention points.
- :mod:`mtr_kinematic.synthetic`: the synthetic WOMD scenario generator and ready-to-train workspaces (uses data).
- :mod:`mtr_kinematic.study`: the research harness: the paper's suites of runs, their records, tables and figures.

Importing the package never imports TensorFlow or upstream MTR code; it registers the kinematic decoder
into the portable registry and into upstream's decoder registry: at once if upstream's
``mtr.models.motion_decoder`` is already imported, otherwise as soon as it is imported.
:func:`register` (idempotent) also imports upstream's decoder package itself when it can.
"""

from __future__ import annotations

__version__ = "0.1.0"

__all__ = ["__version__", "register"]


def register(import_upstream: bool = True) -> None:
    """Register the kinematic decoder heads (idempotent).

    Puts ``KinematicMTRDecoder`` into the portable backend's decoder registry and a subclass of upstream's
    ``MTRDecoder`` into ``mtr.models.motion_decoder.__all__``: now, if that package is imported (or, with
    ``import_upstream``, importable), else as soon as it is imported. Safe to call any number of times.
    """
    from mtr_kinematic.plugin import register_all

    register_all(import_upstream=import_upstream)


register(import_upstream=False)  # importing this package never imports upstream code
