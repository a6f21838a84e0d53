"""The `datagraph` command: a typer app, thin over the library."""

from datagraph_cli.cli.app import main

__all__ = ["main"]
