"""The project's one base exception (the bottom layer, so every layer can raise it)."""


class EyesyncError(Exception):
    """A known, user-facing error: entry points print it on one line and exit 1."""
