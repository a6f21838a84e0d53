"""`python -m datagraph_cli` runs the `datagraph` command."""

from datagraph_cli.cli import main

main()
