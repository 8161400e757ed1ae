"""The ``helivs`` command line: the top floor, the one place with argparse (``helivs.cli``,
one module per subcommand in ``helivs.commands``)."""

#: The package version (pyproject.toml reads it from here).
__version__ = "0.1.0"
