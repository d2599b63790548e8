"""The library's argument error, shared by the planner and the route graph (no imports, so both can use it)."""

from __future__ import annotations


class PlanArgumentError(ValueError):
    """A ``plan`` argument is invalid; carries the field, what was expected and what was given."""

    def __init__(self, field: str, expected: str, given: object):
        self.field, self.expected, self.given = field, expected, given
        super().__init__(f"{field}: expected {expected}, got {given}")
