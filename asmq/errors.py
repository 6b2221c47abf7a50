"""Errors worded as one line for the user, shared by modules that must not import each other."""


class ConfigError(ValueError):
    """A configuration problem, worded as one line for the user."""
