"""Typed exceptions.  The CLI maps :class:`InputError` to exit status 2."""


class JaxsuspError(Exception):
    """Base class of every error jaxsusp raises on purpose."""


class InputError(JaxsuspError, ValueError):
    """Bad user input: unknown names, non-physical or non-finite values, malformed files."""


class SolverError(JaxsuspError, RuntimeError):
    """No solver could produce a verifiable answer (not the same as an infeasible design)."""


class ConfigurationError(JaxsuspError, RuntimeError):
    """The process is not set up as the package needs (e.g. float64 off): call configure()."""
