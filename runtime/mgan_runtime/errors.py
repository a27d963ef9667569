"""Exceptions of the toolkit.

Every error a user can cause (a bad file, a wrong shape, an impossible option) is raised as a
subclass of :class:`MganError`; the command-line tools print its message as one line and exit
with status 2. The message says what was expected and what was found, and names the file.
"""


class MganError(Exception):
    """Base class of the errors a user can cause; the CLIs turn it into one line, exit 2."""


class UsageError(MganError):
    """A command line argparse cannot parse (unknown option, missing argument, bad choice)."""


class MapsError(MganError):
    """A map tensor or a map file that does not follow the maps contract."""


class CaptureError(MganError):
    """A capture folder that cannot be read or does not agree with itself."""


class LatentError(MganError):
    """A latent.npz that is malformed or belongs to another model."""


class ModelError(MganError):
    """A model bundle or checkpoint that is missing, altered or of another kind."""


class CheckpointError(ModelError):
    """A torch checkpoint of another architecture, truncated, or of an unknown format."""


class DataError(MganError):
    """A dataset folder with no readable material, or inconsistent material sizes."""


class MarkerError(MganError):
    """Raw photos in which the printed marker frame cannot be used."""
