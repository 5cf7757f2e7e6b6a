"""Where the packaged Hydra configs live. The lowest floor of the package: every stage (mining,
the CLI, the tests) may ask for it, and it imports nothing of ``sah_cli`` but the config package."""

from __future__ import annotations

from pathlib import Path


def conf_dir() -> Path:
    """The packaged Hydra config folder (``conf/`` in a checkout, ``sah_cli/conf`` when installed)."""
    import sah_cli.conf

    return Path(sah_cli.conf.__file__).resolve().parent
