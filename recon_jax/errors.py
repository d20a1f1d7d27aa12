"""User-facing errors: the CLI prints these as one line and exits non-zero, no traceback."""


class UserError(Exception):
    """Bad input from the user (path, flag value, file contents).

    The message must name the file or flag and the problem in one line.
    """
