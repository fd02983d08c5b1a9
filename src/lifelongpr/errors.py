"""Exception types shared by the whole package.

Every error caused by bad input derives from :class:`LifelongPRError` (and from ``ValueError``), so
the command line can turn it into a one-line message and a non-zero exit code.
"""


class LifelongPRError(ValueError):
    """Bad input: the message names the file or field and what was expected."""


class ConfigError(LifelongPRError):
    """A configuration or protocol file (or a ``--set`` override) is invalid."""


class DataError(LifelongPRError):
    """A data file (submap, CSV, pickle) is missing, malformed or inconsistent."""


class CheckpointError(LifelongPRError):
    """A checkpoint is missing, corrupt, or belongs to another model or version."""


class PluginError(LifelongPRError):
    """A plugin (an entry point of ``lifelongpr.models`` / ``lifelongpr.strategies``) is broken."""
