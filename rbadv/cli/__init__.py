"""The command line, ``rbadv <command>``: ``main`` dispatches to one module per command."""
from rbadv.cli.main import main

__all__ = ["main"]
