"""The ``diffshade`` command line: ``render``, ``compare``, ``fit``, ``scenes``, ``demo``.

``positive_int_arg`` and ``number_arg`` are the argparse types of its counts and
numbers, public so that scripts with their own command lines (``fits/``) check
them the same way.
"""

from .._validate import number_arg as number_arg, positive_int_arg as positive_int_arg
from ._main import UserError as UserError, main as main
