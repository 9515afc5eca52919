"""The `mpreg` command line: thin typer commands over the Python API."""
