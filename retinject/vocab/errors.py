"""Errors that reach the operator as one clear line (never a traceback)."""


class UserError(Exception):
    """Bad input from outside (file, argument, device answer): printed as 'retinject: <message>', exit 2."""


class ConfigError(ValueError):
    """Invalid configuration; the message names the key, the value and what is allowed."""
