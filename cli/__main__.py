"""`python -m mpreg.cli` runs the mpreg command."""

from mpreg.cli.main import main

main()
