"""Errors that reach the user as one line, never as a traceback."""


class UserError(Exception):
    """Bad input from the user: a file, a key or a value; the message names it."""


class ConfigError(UserError):
    """A configuration file that cannot be used as it is."""
