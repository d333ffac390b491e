"""`python -m drat_cli` is the `drat` command."""

from drat_cli.cli import main

main(prog_name="drat")
