"""The one exception family quadtcn raises for bad input."""


class QuadtcnError(Exception):
    """Base class: a one-line, user-facing message saying what and where."""


class DataError(QuadtcnError, ValueError):
    """A dataset, file or array is malformed (message names the file, row or field)."""


class ConfigError(QuadtcnError, ValueError):
    """An unknown option or inconsistent setting (message names the allowed values)."""


class DivergenceError(QuadtcnError, FloatingPointError):
    """A rollout or a training run produced NaN or inf (message names the step)."""


class Interrupted(KeyboardInterrupt):
    """Training stopped by SIGINT or SIGTERM at a step boundary; the message says what was saved."""
