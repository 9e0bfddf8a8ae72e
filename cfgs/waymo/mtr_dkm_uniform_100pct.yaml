# DKM baseline: bicycle model (F4) mean rollout, uniform variance (sigma 1 m, rho 0), 100% of the WOMD training split, 30 epochs.
_BASE_CONFIG_: _base_/mtr_2m.yaml
MODEL:
    MOTION_DECODER:
        NAME: KinematicMTRDecoder
        KINEMATICS:
            FORMULATION: F4
            VARIANCE: uniform
