"""The name under which fits/fit_cornell_walls.py takes diffshade's argparse type for counts.

The helper itself is public in diffshade (``diffshade.cli.positive_int_arg``, as
``diffshade.io.write_json`` and ``diffshade.io.json_ready`` are for result files),
so that it exists once; the other scripts import it from there.

Neighbours: fits/fit_cornell_walls.py (which puts this folder on ``sys.path``).
"""

from __future__ import annotations

from diffshade.cli import positive_int_arg as positive_int

__all__ = ["positive_int"]
