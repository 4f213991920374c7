"""The one error type users see: the CLI prints ``error: <message>`` and exits with code 2."""


class PpacapError(Exception):
    """A problem with the user's input (a file, a parameter, a pipeline) rather than a bug."""
