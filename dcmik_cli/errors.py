"""The one exception type that the command line turns into a single stderr line and exit status 2."""


class DcmikError(Exception):
    """Bad input from the user: a missing or corrupt file, an invalid option, a mismatched checkpoint."""
