"""What every ``ilqarm`` subcommand module shares: the common exit codes and error output.

Codes every command uses: 0 done, 1 internal error, 2 bad input (nothing is written for it).
Each module adds its own from 3 up (see its docstring)."""

from __future__ import annotations

import sys

EXIT_OK, EXIT_ERROR, EXIT_BAD_INPUT = 0, 1, 2


def err(message: str) -> None:
    """An error or warning line on stderr, prefixed like every other ``ilqarm`` message."""
    print(f"ilqarm: {message}", file=sys.stderr, flush=True)
