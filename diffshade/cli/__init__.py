"""The ``diffshade`` command line: ``render``, ``compare``, ``fit``, ``scenes``, ``demo``.

``positive_int_arg`` is the argparse type of its counts, public so that scripts
with their own command lines (``fits/``) check counts the same way.
"""

from .._validate import positive_int_arg as positive_int_arg
from ._main import UserError as UserError, main as main
