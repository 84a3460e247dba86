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
    """A declared parameter (a method's hyperparameter, a training setting) is unknown or outside its range.

    The message names the Python argument (``TrainConfig: steps must be >= 1, got 0``); ``flag``
    and ``detail``, when set, let the CLI say it with the flag instead (``--steps must be >= 1``).
    """

    def __init__(self, message: str, *, owner: str | None = None, argument: str | None = None, flag: str | None = None, detail: str | None = None):
        super().__init__(message)
        self.owner, self.argument, self.flag, self.detail = owner, argument, flag, detail

    def cli_message(self) -> str:
        """The message with the CLI flag in place of the Python argument."""
        if self.flag is None or self.detail is None:
            return str(self)
        return f"{self.owner}: {self.flag} {self.detail}" if self.owner and self.owner != "TrainConfig" else f"{self.flag} {self.detail}"


class TrainConfigError(ParameterError, TrainingError):
    """A training setting outside its declared range (a :class:`TrainingError` too, as it always was)."""
