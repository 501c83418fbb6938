"""The one exception type a user sees as a one-line message (the CLI prints it and exits 2)."""


class SwarmnavError(Exception):
    """A problem with the user's input or files, explained in one line."""
