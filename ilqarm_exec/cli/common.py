"""What every ``ilqarm`` subcommand module shares: the common exit codes, error output and
argument types.

Codes every command uses: 0 done, 1 internal error, 2 bad input (nothing is written for it).
Each module adds its own from 3 up (see its docstring)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable

EXIT_OK, EXIT_ERROR, EXIT_BAD_INPUT = 0, 1, 2


def err(message: str) -> None:
    """An error or warning line on stderr, prefixed like every other ``ilqarm`` message."""
    print(f"ilqarm: {message}", file=sys.stderr, flush=True)


def non_negative_float(text: str) -> float:
    """argparse type: a finite number >= 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value >= 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a non-negative finite number, got {text}")
    return value


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {value}")
    return value


def non_negative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be non-negative, got {value}")
    return value


def port_number(text: str) -> int:
    """argparse type: a TCP port, 1-65535."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 0 < value <= 65535:
        raise argparse.ArgumentTypeError(f"must be a port number (1-65535), got {value}")
    return value


def positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value > 0 or value != value or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive finite number, got {text}")
    return value


def csv_list(known: tuple[str, ...], what: str, all_of: tuple[str, ...] | None = None) -> Callable[[str], list[str]]:
    """A comma-separated subset of ``known``; 'all' is ``all_of`` (default: every one known)."""
    def parse(text: str) -> list[str]:
        items = [t.strip() for t in text.split(",") if t.strip()]
        if not items:
            raise argparse.ArgumentTypeError(f"empty list of {what}")
        if items == ["all"]:
            return list(all_of or known)
        bad = [t for t in items if t not in known]
        if bad:
            raise argparse.ArgumentTypeError(
                f"unknown {what} {', '.join(bad)} (known: {', '.join(known)})")
        return list(dict.fromkeys(items))
    return parse
