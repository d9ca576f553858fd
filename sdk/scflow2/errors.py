"""Exception types of the scflow2 SDK.

Every public entry point raises one of these, with a message that names the argument that
is wrong and says what to do about it.
"""


class Scflow2Error(Exception):
    """Base class of every error this package raises on purpose."""


class InputError(Scflow2Error, ValueError):
    """An argument of a public call is invalid (shape, dtype, units, values)."""


class ModelLoadError(Scflow2Error, RuntimeError):
    """A model folder cannot be loaded (missing/corrupt graph, manifest mismatch, provider)."""
