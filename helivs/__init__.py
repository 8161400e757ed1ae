"""The ``helivs`` command line: the top floor, the one place with argparse (``helivs.cli``,
one module per subcommand in ``helivs.commands``)."""
