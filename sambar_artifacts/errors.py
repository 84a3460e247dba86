"""Exceptions. Every message is one line that names the file or argument and the problem."""


class SambarError(Exception):
    """Base class for errors the CLI reports as a one-line message and a non-zero exit."""


class BundleError(SambarError):
    """A bundle on disk (or on the Hub) is missing, malformed or inconsistent."""


class SpecVersionError(BundleError):
    """The manifest was written by a newer, incompatible major version of the spec."""


class DemoError(SambarError):
    """A demonstration set is missing, malformed or does not fit the policy."""


class TrainingError(SambarError):
    """Training could not proceed (bad hyperparameter, NaN loss, missing importance)."""


class HubError(SambarError):
    """Talking to the Hub failed: bad repo id, missing repo or revision, refused token, network."""


class RegistryError(SambarError):
    """A plug-in name is unknown, untrusted, or its package fails to load."""


class ParameterError(SambarError):
    """A method's hyperparameter is unknown or outside its declared range."""
