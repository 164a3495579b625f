"""Exceptions that the command line and the server turn into clear one-line messages."""


class RigError(Exception):
    """Base class of every error that cartrig reports to a user without a traceback."""


class RigInputError(RigError, ValueError):
    """Bad input: the message says what was wrong and what is allowed. Nothing was changed."""


class DesignNotCertifiedError(RigError):
    """A design could not be certified (solver failure or an LMI that does not hold)."""
