"""The one base class of every validated input error, and how recipes report them.

An ``InputError`` names the file, key or item at fault in one line and is raised before any work
starts; the recipes print it without a traceback (a traceback means a bug in gridrl).
"""

from __future__ import annotations

import functools
import sys


class InputError(ValueError):
    """Bad input (a file, a config key, a snapshot field); the message names it, in one line."""


def exit_on_input_error(main):
    """Wrap a recipe's ``main``: an ``InputError`` (or a missing file, named by gridrl's message) prints
    ``error: <message>`` to stderr and exits with 2."""

    @functools.wraps(main)
    def wrapper(*args, **kwargs):
        try:
            return main(*args, **kwargs)
        except (InputError, FileNotFoundError) as err:
            print(f"error: {err}", file=sys.stderr)
            sys.exit(2)

    return wrapper
