"""crhil: hardware-in-the-loop control of tendon-driven continuum robots."""

from crhil.errors import (
    ConfigError,
    CrhilError,
    DriverError,
    DriverFaultError,
    DriverTimeoutError,
    LimitError,
    PlanFileError,
)

__version__ = "0.1.0"

__all__ = [
    "ConfigError",
    "CrhilError",
    "DriverError",
    "DriverFaultError",
    "DriverTimeoutError",
    "LimitError",
    "PlanFileError",
    "__version__",
]
