"""The version of tether, in one place below every other module (pyproject.toml reads it too)."""

__version__ = "0.1.0"
