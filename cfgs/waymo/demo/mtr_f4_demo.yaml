# The demo's kinematic head F4 (tools/demo.py): the demo's miniature MTR (mtr_base_demo.yaml) with the F4 head.
_BASE_CONFIG_: mtr_base_demo.yaml
MODEL:
    MOTION_DECODER:
        NAME: KinematicMTRDecoder
        KINEMATICS:
            FORMULATION: F4
            VARIANCE: paper
