"""The error hierarchy: every bad input raises a ForesightError subclass saying what, where and why."""

from __future__ import annotations


class ForesightError(Exception):
    """Base class of every error the package raises on purpose; the CLI prints it without a traceback."""


class DataError(ForesightError):
    """Rollout or feature data that does not match its contract (shapes, dtypes, NaNs, missing keys, order)."""


class CheckpointError(ForesightError):
    """A checkpoint file that cannot be read or does not match the model it is loaded into."""


class ConfigError(ForesightError):
    """A configuration value that is out of range or inconsistent with the data or another value."""


class PluginError(ForesightError, KeyError):
    """An entry-point plugin that is unknown, fails to import or has the wrong type."""

    def __str__(self) -> str:
        # KeyError.__str__ would wrap the message in quotes.
        return str(self.args[0]) if self.args else ""


class ServeError(ForesightError):
    """`foresight serve`: an error reply of the monitor server, or a server / policy server that cannot be used."""


class TrainingError(ForesightError):
    """Training that cannot go on: a non-finite loss, or weights that became NaN / infinite."""


def foresight_cause(err: BaseException) -> ForesightError | None:
    """`err` itself or the first ForesightError it was raised from (libraries wrap ours in their own)."""
    seen: set[int] = set()
    stack: list[BaseException | None] = [err]
    while stack:
        e = stack.pop()
        if e is None or id(e) in seen:
            continue
        seen.add(id(e))
        if isinstance(e, ForesightError):
            return e
        stack += [e.__cause__, e.__context__]
    return None
