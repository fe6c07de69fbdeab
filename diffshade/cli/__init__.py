"""The ``diffshade`` command line: ``render``, ``compare``, ``fit``, ``scenes``, ``demo``."""

from ._main import UserError as UserError, main as main
