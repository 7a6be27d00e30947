"""The one error a bag that cannot be read or written raises."""

from __future__ import annotations


class BagError(ValueError):
    """A bag that cannot be read or written; the one-line message names the file."""
