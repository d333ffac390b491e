# Plain relabelled TD target r_j + γ(1 − d)·V̄(s'), as HTR, HFR and AIR use (SPEC §5).
target:
  name: td
  horizon: 20                 # window length H the base samples; td reads every step on its own
