# DKM baseline: bicycle model (F4) mean rollout, directly learned sigma_x, sigma_y, rho, 100% of the WOMD training split, 30 epochs.
_BASE_CONFIG_: _base_/mtr_2m.yaml
MODEL:
    MOTION_DECODER:
        NAME: KinematicMTRDecoder
        KINEMATICS:
            FORMULATION: F4
            VARIANCE: learnable
