"""Errors meant for people: the CLI prints them as one line and exits with code 2."""


class TetherError(Exception):
    """Base of every error tether raises about its user's input."""


class DatasetError(TetherError):
    """A dataset is malformed; the message names the file, the field and the first bad row."""


class ConfigError(TetherError):
    """An option, algorithm name or run folder that cannot be used as given."""
