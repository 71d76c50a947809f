"""eyesync: hand-eye, time-offset and line-scale calibration of a robot-mounted camera.

The repository root is the ``eyesync`` package (pyproject.toml maps it): ``eyesync.factors`` (pure math),
``eyesync.service`` (graph building, the process, the wire, the logs), ``eyesync.clients`` (programs that
talk to it, the CLI) and ``eyesync.simdata`` (synthetic data with truth), so nothing in a user's
environment named ``service`` or ``factors`` is shadowed.
"""


def __getattr__(name: str):
    """``__version__``, looked up at its first use: importlib.metadata costs ~30 ms at every start."""
    if name != "__version__":
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    from importlib.metadata import PackageNotFoundError, version

    try:
        value = version("eyesync")
    except PackageNotFoundError:  # run from a checkout that was not installed
        value = "0+unknown"
    globals()["__version__"] = value
    return value
