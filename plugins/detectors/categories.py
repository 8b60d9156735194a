"""Class to category by the cell config's class table (paper Table I).

The table is configuration: a new class is a line in the cell config plus data (and a
catalogue shape for the classical detector), never code.
"""

from __future__ import annotations

from collections.abc import Mapping

from mlmd.components import StageError
from mlmd.model import Category


def category_of(classes: Mapping[str, Category], class_name: str) -> Category:
    """The category of ``class_name`` in the cell's ``classes`` table.

    A detector that names a class the table does not list is a mismatch between its
    weights and the cell config, which the job cannot recover from: ``StageError``.
    """
    try:
        return classes[class_name]
    except KeyError:
        raise StageError(
            f"detector reported class {class_name!r}, which the cell config's classes table "
            f"does not list (known: {', '.join(classes)})"
        ) from None
