"""Exception types raised by isomitsuba.

All of them derive from :class:`ValueError` (bad input, not a bug), so callers that
only care about "the input was refused" can catch that.
"""


class IsoError(ValueError):
    """Base class of every error isomitsuba raises for bad input."""


class VolumeFormatError(IsoError):
    """A volume file is malformed: truncated, inconsistent header, wrong magic."""


class VolumeDataError(IsoError):
    """Volume samples are unusable: not 3-D, too small, NaN/inf, bad spacing."""


class ParameterError(IsoError):
    """A plugin parameter is unknown, missing, or out of range."""


def check_choice(kind: str, value: str, valid) -> str:
    """Return ``value`` if it is one of ``valid``, else raise :class:`ParameterError`
    naming the parameter, echoing the value and listing the valid choices."""
    valid = list(valid)
    if value not in valid:
        raise ParameterError(
            f'Invalid {kind} "{value}", must be one of: {", ".join(valid)}')
    return value
