"""The ``wme`` command line: data (info, build, behaviour, list) | model fit | evaluate pendulum |
train | bench (ope, d4rl) | demo.

Each command is a dataclass in ``wme.cli.data``, ``wme.cli.models``, ``wme.cli.studies`` or
``wme.cli.train`` whose fields tyro turns into options; the CLI only parses and calls library
functions that users can call from Python too. :func:`main` is the console script.
"""

from wme.cli.main import COMMANDS, CommandLineError, main, parse_command

__all__ = ["COMMANDS", "CommandLineError", "main", "parse_command"]
