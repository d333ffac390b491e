"""Meta-RL bases (pearl, maml, mql); what they share is `drat_cli.bases.common`."""
