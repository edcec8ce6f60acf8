"""`python -m vinn`: the CLI."""
from .tools.cli import main

main()
