# Kinematic heads per centre-object type (see mtr_mixed_100pct.yaml), 1% of the WOMD training split (every
# 100th scenario), 50 epochs. The LR decay epochs keep upstream's fractions of training (22-28 of 30 -> 37-47 of 50).
_BASE_CONFIG_: mtr_mixed_100pct.yaml
DATA_CONFIG:
    SAMPLE_INTERVAL: {
        'train': 100,
        'test': 1
    }
OPTIMIZATION:
    NUM_EPOCHS: 50
    DECAY_STEP_LIST: [37, 40, 43, 47]
