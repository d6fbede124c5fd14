"""Reading users' text files (CSV logs, phantom curves, estimates) in bounded memory.

Every reader of a user's text file goes through :func:`text_lines`, which
streams the file line by line and refuses what no such file contains: a
line longer than ``max_line`` characters (a binary file, or one padded with
NULs, would otherwise be read whole into memory before anything checks it),
NUL characters, bytes that are not UTF-8.  Each refusal is a
:class:`~device.errors.DataFormatError` naming the file and the line.
"""

from __future__ import annotations

import gzip
import io
import zlib
from collections.abc import Iterator
from pathlib import Path

from device.errors import DataFormatError

#: the longest line a palpate text input may have (a joint log's row is ~200 characters)
MAX_LINE = 65536


def open_text(path: str | Path) -> io.TextIOBase:
    """Open ``path`` as UTF-8 text (gzip-compressed files decompressed); DataFormatError when it cannot be opened."""
    path = Path(path)
    if not path.exists():
        raise DataFormatError(f"{path}: no such file")
    if path.is_dir():
        raise DataFormatError(f"{path}: is a folder, expected a file")
    try:
        with open(path, "rb") as fh:
            gzipped = fh.read(2) == b"\x1f\x8b"
        if gzipped:
            return io.TextIOWrapper(gzip.open(path, "rb"), encoding="utf-8-sig", errors="strict", newline="")
        return open(path, encoding="utf-8-sig", errors="strict", newline="")
    except OSError as exc:
        raise DataFormatError(f"{path}: cannot be read ({exc.strerror or exc})") from None


def text_lines(path: str | Path, max_line: int = MAX_LINE, what: str = "text file") -> Iterator[tuple[int, str]]:
    """Yield ``(line number, line)`` of ``path`` (1-based; the line without its end), in bounded memory.

    Parameters
    ----------
    path : the file (plain or gzip-compressed)
    max_line : the longest accepted line, characters
    what : what the file should be, for the messages ("joint log CSV", ...)

    Raises
    ------
    DataFormatError
        The file is missing or unreadable, not UTF-8 text, has a NUL character
        or a line longer than ``max_line`` (each naming the file and line).
    """
    path = Path(path)
    with open_text(path) as fh:
        lineno = 0
        while True:
            lineno += 1
            try:
                line = fh.readline(max_line + 2)       # room for the line's end ("\r\n")
            except UnicodeDecodeError:
                raise DataFormatError(f"{path}:{lineno}: not UTF-8 text: not a {what}") from None
            except (OSError, EOFError, zlib.error) as exc:   # a truncated or corrupt .gz
                raise DataFormatError(f"{path}:{lineno}: cannot be read ({exc}): not a {what}") from None
            if not line:
                return
            text = line.rstrip("\r\n")
            if len(text) > max_line:
                raise DataFormatError(f"{path}:{lineno}: a line longer than {max_line} characters: not a {what}")
            if "\0" in line:
                raise DataFormatError(f"{path}:{lineno}: contains NUL bytes (a binary or padded file): not a {what}")
            yield lineno, text
