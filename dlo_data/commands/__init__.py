"""CLI sub-commands, one module each; every module exposes `register(app)`.

Modules import their heavy dependencies inside the command functions so `dlo-data --help`
stays fast and works without the optional extras.
"""

COMMAND_MODULES = (
    "generate",
    "ingest",
    "inspect",
    "stats",
    "release",
    "serve",
    "train",
    "upgrade",
)
