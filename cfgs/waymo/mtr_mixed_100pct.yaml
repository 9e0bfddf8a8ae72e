# Kinematic heads per centre-object type (KINEMATICS.PER_TYPE), 100% of the WOMD training split, 30 epochs.
# Vehicles: F4 (acceleration, steering; the bicycle model). Pedestrians and cyclists: F2 (acceleration
# vectors), which can turn on the spot: in the representation-error table of docs/kinematics.md F4's
# steering bound binds on far more of their moving steps than of vehicles', F2's acceleration bound on
# almost none.
_BASE_CONFIG_: _base_/mtr_2m.yaml
MODEL:
    MOTION_DECODER:
        NAME: KinematicMTRDecoder
        KINEMATICS:
            FORMULATION: F4
            VARIANCE: paper
            PER_TYPE:
                PEDESTRIAN: {FORMULATION: F2}
                CYCLIST: {FORMULATION: F2}
