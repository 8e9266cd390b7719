"""The one error type of the data layer: it names the file and the field at fault."""

from __future__ import annotations

from pathlib import Path


class DatasetError(ValueError):
    """A dataset on disk, or a frame handed to the writer, is not what the schema says.

    ``str(err)`` reads ``<file>: <field>: <what is wrong>``; ``err.path`` and ``err.field`` hold the parts.
    """

    def __init__(self, path: str | Path | None, field: str | None, message: str):
        self.path = None if path is None else Path(path)
        self.field = field
        self.message = message
        where = [str(self.path)] if self.path is not None else []
        if field:
            where.append(f"field {field!r}")
        super().__init__(": ".join([*where, message]))
