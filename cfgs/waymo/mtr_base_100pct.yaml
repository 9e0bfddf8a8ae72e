# MTR baseline (MTRDecoder, Gaussian over positions), 100% of the WOMD training split, 30 epochs.
_BASE_CONFIG_: _base_/mtr_2m.yaml
