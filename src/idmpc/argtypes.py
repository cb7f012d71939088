"""Argument types and the help formatter shared by every ``idmpc`` subcommand."""

from __future__ import annotations

import argparse
import math
import tempfile
from pathlib import Path


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Defaults in every option's help; descriptions keep their line breaks.

    An option whose help states its default itself, or whose default is empty (None, False, []), is left
    as written: "(default: None)" would say nothing, or contradict the help's own default.
    """

    def _get_help_string(self, action):
        text = action.help or ""
        if "(default" in text or action.default is None or action.default is False or action.default == []:
            return text
        return super()._get_help_string(action)


def int_list(text: str) -> list[int]:
    """``"1,2,3"`` -> ``[1, 2, 3]``; ``""`` -> ``[]``."""
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


def positive_float(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (x > 0 and math.isfinite(x)):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return x


def _int_at_least(text: str, lowest: int) -> int:
    try:
        x = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if x < lowest:
        raise argparse.ArgumentTypeError(f"must be >= {lowest}, got {text}")
    return x


def positive_int(text: str) -> int:
    return _int_at_least(text, 1)


def nonnegative_int(text: str) -> int:
    return _int_at_least(text, 0)


def nonnegative_float(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (x >= 0 and math.isfinite(x)):
        raise argparse.ArgumentTypeError(f"must be a number >= 0, got {text}")
    return x


def _check_writable(path: Path, what: str) -> None:
    """A file can be created at or under ``path``: its nearest existing ancestor is a directory we can
    write in (checked by creating and removing a file there, as permissions alone do not tell for root)."""
    base = path
    while not base.exists():
        if base.parent == base:
            break
        base = base.parent
    if not base.is_dir():
        raise argparse.ArgumentTypeError(f"cannot create {what} {str(path)!r}: {str(base)!r} is a file, not a directory")
    try:
        with tempfile.TemporaryFile(dir=base):
            pass
    except OSError as e:
        raise argparse.ArgumentTypeError(f"cannot write {what} {str(path)!r}: {str(base)!r} is not writable "
                                         f"({e.strerror or e})") from None


def output_dir(text: str) -> str:
    """A directory that exists or can be created, and that files can be written in."""
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} exists and is not a directory")
    _check_writable(path, "the directory")
    return text


def output_file(text: str) -> str:
    """A file path that can be written (its directory created if need be); not an existing directory."""
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a directory, expected a file path")
    if path.exists():
        try:
            with open(path, "ab"):
                pass
        except OSError as e:
            raise argparse.ArgumentTypeError(f"cannot write {text!r} ({e.strerror or e})") from None
    else:
        _check_writable(path, "the file")
    return text
