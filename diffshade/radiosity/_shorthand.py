"""Method objects from their string shorthands: one rule for radiosity's solvers and form-factor methods.

``solve(method="jacobi", tol=1e-8)`` means ``solve(method=Jacobi(tol=1e-8))``, and
``form_factor_matrix(p, "contour", samples=16)`` means ``Contour(samples=16)``.
Options belong on the object: given with an object, or not among the named
class's fields, they are an error that names them.

Neighbours: ``_solve.py`` (``as_solver``) and ``_form_factors.py``
(``as_form_factor_method``), which call ``from_shorthand`` with their classes.
"""

from __future__ import annotations

import dataclasses

__all__ = ["from_shorthand"]


def from_shorthand(value, classes: dict, base: type, what: str, options: dict, hints: dict | None = None):
    """``value`` if it is a ``base`` object (and no options are given), else ``classes[value](**options)``.

    Args:
        value: an instance of ``base``, or a key of ``classes``.
        classes: shorthand name -> final class.
        base: the abstract class the objects share.
        what: what is being chosen, for the messages (``"radiosity solver"``).
        options: keyword options for the named class; None values count as not given.
        hints: optional option name -> a reason appended when that option is unknown.
    """
    given = {k: v for k, v in options.items() if v is not None}
    if isinstance(value, base):
        if given:
            name = type(value).__name__
            raise ValueError(f"{what}: {name} given with options {sorted(given)}: set them on the object "
                             f"({name}(...)) instead")
        return value
    if not (isinstance(value, str) and value in classes):
        objects = ", ".join(f"{cls.__name__}(...)" for cls in classes.values())
        raise ValueError(f"{what}: unknown method {value!r}; choose one of {tuple(classes)} or an object ({objects})")
    cls = classes[value]
    unknown = sorted(set(given) - {f.name for f in dataclasses.fields(cls)})
    if unknown:
        hint = "".join(f" ({hints[k]})" for k in unknown if hints and k in hints)
        raise ValueError(f"{what}: method {value!r} ({cls.__name__}) has no option {', '.join(unknown)}{hint}")
    return cls(**given)
