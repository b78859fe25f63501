"""Errors meant for people: the CLI prints them as one line and exits with code 2; and `notice`,
the one line on stderr for what a person must know but that stops nothing."""

import sys


class TetherError(Exception):
    """Base of every error tether raises about its user's input."""


class DatasetError(TetherError):
    """A dataset is malformed; the message names the file, the field and the first bad row."""


class ConfigError(TetherError):
    """An option, algorithm name or run folder that cannot be used as given."""


def notice(message: str) -> None:
    """`tether: MESSAGE` as one line on stderr (a resumed run's step, a damaged file skipped)."""
    print(f"tether: {' '.join(str(message).split())}", file=sys.stderr, flush=True)
