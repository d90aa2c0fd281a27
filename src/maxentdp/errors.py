"""User-facing errors: one paragraph naming the problem and the fix, never a traceback."""


class UserError(Exception):
    """Base class of the errors the command line prints as one paragraph (exit status 2)."""

    exit_code = 2


class ConfigError(UserError):
    """A configuration value or combination that cannot work."""


class EnvError(UserError):
    """An environment that cannot be trained on."""


class RunDirError(UserError):
    """A run directory that is missing, foreign, or would be overwritten."""


class CheckpointError(UserError):
    """A checkpoint that cannot be read or written."""


class CheckpointMismatch(CheckpointError):
    """A valid checkpoint whose arrays do not fit the configuration it is loaded for (``problems``: the
    arrays named, with both shapes); ``meta`` is the checkpoint's ``checkpoint.CheckpointMeta``."""

    def __init__(self, message: str, path=None, meta=None, problems: list | None = None):
        super().__init__(message)
        self.path, self.meta, self.problems = path, meta, problems or []


class RenderError(UserError):
    """Off-screen rendering (videos) is not possible on this machine."""


class NonFiniteError(UserError):
    """A NaN or inf appeared in training; the run stopped before saving it."""

    exit_code = 3


class EnvFailure(UserError):
    """A user environment raised in reset or step mid-run; the last good state was checkpointed first."""

    exit_code = 4
