"""One error family for everything a user can get wrong.

Messages are built from the facts (file, episode, step, what is wrong) so the CLI can print them
without a traceback. Exit code 2 means bad input, 1 an internal failure.
"""

from __future__ import annotations


class DloDataError(Exception):
    """Base of all user-facing errors; `exit_code` tells the CLI how to exit."""

    exit_code = 2

    def __init__(
        self,
        message: str,
        *,
        file: str | None = None,
        episode: int | None = None,
        step: int | None = None,
    ) -> None:
        self.file = file
        self.episode = episode
        self.step = step
        where = []
        if file is not None:
            where.append(str(file))
        if episode is not None:
            where.append(f"episode {episode}")
        if step is not None:
            where.append(f"step {step}")
        self.reason = message
        super().__init__(f"{': '.join([', '.join(where), message]) if where else message}")


class SchemaVersionError(DloDataError):
    """A dataset written with a schema this reader cannot read."""


class DatasetCorruptError(DloDataError):
    """Files on disk disagree with the manifest or cannot be decoded."""


class InvalidRecordError(DloDataError):
    """An episode record handed to the writer breaks the schema or the action rules."""


class RecipeError(DloDataError):
    """A generation recipe or perception profile is missing or malformed."""


class MissingDependencyError(DloDataError):
    """An optional extra (sim, vision, torch, ...) is needed but not installed: exit 2, like
    any other thing the user can fix before running the command again."""


class RegenerationLimitError(DloDataError):
    """An episode failed in simulation more often than the recipe allows (the physics settings
    are unstable, not the input): exit 1."""

    exit_code = 1
