"""Error types shared by every stage.

An :class:`InputError` is raised for bad user input. Its message names the file,
the field and what was expected, and the CLI prints it as one line (no traceback).
"""

from __future__ import annotations

import os

#: what a reader reports for an absent file (a folder in its place is reported as such)
NO_SUCH_FILE = "no such file"


class InputError(ValueError):
    """Bad user input: one clear message naming the file, the field and what was expected."""

    def __init__(self, path, field: str, expected: str, found: str | None = None):
        if found == NO_SUCH_FILE and path is not None and os.path.isdir(path):
            found = "a folder, not a file"      # the readers' is_file() test fails on a folder too
        self.path = str(path) if path is not None else None
        self.field = field
        self.expected = expected
        self.found = found
        where = f"{self.path}: " if self.path else ""
        got = f" (found {found})" if found is not None else ""
        super().__init__(f"{where}{field}: expected {expected}{got}")
