# A MAML-style gradient meta-learner: ProMP's LVC inner step with exact second-order
# meta-gradients, PPO (ProMP) or TRPO (the MAML paper's) outer step, linear baselines.
# A family's registry/envs/<name>.yaml refines it under `bases: maml:`.
# Its defaults are written once, in the plugin's Config dataclass: src/drat_cli/bases/maml/base.py (MamlConfig).
base:
  name: maml
