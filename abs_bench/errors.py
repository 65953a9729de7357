"""One exception tree for the project, so callers can catch ``AbsBenchError`` alone."""


class AbsBenchError(Exception):
    """Base of every error abs-bench raises on purpose."""


class ConfigError(AbsBenchError):
    """Bad user input: a scenario file, a CLI option, a parameter out of range."""


class DbcError(AbsBenchError):
    """The DBC is missing, unreadable or lacks what the bench needs."""


class FrameDecodeError(AbsBenchError):
    """A frame could not be decoded against the DBC (unknown ID, wrong length, garbage)."""


class DataError(AbsBenchError):
    """Run-time data the application cannot use: a missing frame, a non-finite value.

    Not a user mistake (that is ConfigError): a node meets it on the bus and must survive it.
    """


class BusError(AbsBenchError):
    """The CAN bus could not be opened or failed while in use."""


class BusConflictError(BusError):
    """A second plant or a second ECU shares this bus: this run's data cannot be trusted."""


class BusTimeoutError(BusError):
    """An expected frame or peer did not arrive in time."""


class ObserverDivergedError(AbsBenchError):
    """The observer's covariance stopped being positive definite or its state became non-finite."""
