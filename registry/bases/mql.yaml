# Meta-Q-Learning (Fakoor et al., ICLR 2020): TD3 with a GRU history context, meta-trained
# on the pooled data of all train tasks, adapted at evaluation by propensity-weighted
# updates with a proximal term. Defaults: the reference code's Walker script.
# A family's registry/envs/<name>.yaml refines it under `bases: mql:`.
# Its defaults are written once, in the plugin's Config dataclass: src/drat_cli/bases/mql/base.py (MqlConfig).
base:
  name: mql
