"""Errors raised for bad user input; each message says what to do."""


class BudgetError(ValueError):
    """A training budget that cannot be run as given (sizes that do not divide, too small, ...)."""


class CheckpointError(RuntimeError):
    """A checkpoint that is missing, unreadable or does not match the run that tries to load it."""


class RunDirError(ValueError):
    """A run directory that belongs to another task/configuration, or is otherwise unusable."""


class DeviceMemoryError(RuntimeError):
    """A compiled program needs more device memory than is free where it is about to run."""
