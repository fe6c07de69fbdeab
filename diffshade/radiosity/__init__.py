"""Radiosity: diffuse interreflection as a differentiable linear solve.

The energy balance ``B_i = W_i + rho_i sum_j F_ij B_j``, i.e.
``(I - diag(rho) F) B = W`` with emission ``W = pi L_e``:

- ``make_patches`` splits the scene's surfaces into patches (the accuracy knob);
- ``form_factor(a, b)`` (public contract) and ``point_to_polygon`` are Lambert's
  contour formula (``diffshade/_lambert.py``, shared with area lights);
  ``gather_factors`` are the final gather's, from points (pixels) to patches;
  ``form_factor_matrix`` builds ``F`` by a method object, ``Contour(...)`` with
  visibility or ``Hemicube(resolution)`` (``prepare``'s default), through the
  geometry stage's ray back-ends;
- ``solve`` runs one of five solver objects (``Direct``, ``Jacobi``, ``GaussSeidel``,
  ``Progressive``, ``CG``; their names are shorthands), differentiable by implicit
  differentiation;
- ``prepare(scene, hierarchical=True)`` is hierarchical radiosity (``_hierarchy.py``):
  elements in a quadtree per triangle, links between levels (``HierarchicalF``),
  the solve over the leaves through a ``FormFactorOperator`` whose wholly exposed
  leaves gather at their centroids (``RegatheredF``);
- ``prepare(scene)`` does all of the geometry once and returns a renderer of
  ``scene.params`` (``render(scene, method="radiosity")``, ``fit(..., method="radiosity")``).

Neighbours: ``diffshade.render``, ``diffshade.fit``, ``diffshade.visibility``
(rays), ``diffshade.mitsuba`` (Cornell box references).
"""

from ._form_factors import (
    AbstractFormFactorMethod,
    Contour,
    FormFactorInfo,
    Hemicube,
    as_form_factor_method,
    form_factor,
    form_factor_matrix,
    gather_factors,
    point_to_polygon,
)
from ._hierarchy import DEFAULT_ELEMENTS, DEFAULT_EPS, HierarchicalF, RegatheredF
from ._patches import DEFAULT_COUNT, Patches, locate, make_patches, vertex_average
from ._render import KEPT_PILOTS, RadiosityRenderer, RadiosityTimings, prepare, prepare_to_rtol, prepare_with_timings
from ._solve import CG, AbstractSolver, Direct, FormFactorOperator, GaussSeidel, Jacobi, Progressive, as_solver
from ._solve import METHODS as SOLVER_METHODS
from ._solve import SolveConvergenceError, SolveConvergenceWarning, SolveInfo, solve

__all__ = [
    "form_factor",
    "form_factor_matrix",
    "AbstractFormFactorMethod",
    "Contour",
    "Hemicube",
    "as_form_factor_method",
    "point_to_polygon",
    "gather_factors",
    "FormFactorInfo",
    "Patches",
    "make_patches",
    "DEFAULT_COUNT",
    "locate",
    "vertex_average",
    "solve",
    "as_solver",
    "AbstractSolver",
    "Direct",
    "Jacobi",
    "GaussSeidel",
    "Progressive",
    "CG",
    "SolveInfo",
    "SolveConvergenceWarning",
    "SolveConvergenceError",
    "SOLVER_METHODS",
    "prepare",
    "prepare_with_timings",
    "prepare_to_rtol",
    "KEPT_PILOTS",
    "RadiosityRenderer",
    "RadiosityTimings",
    "FormFactorOperator",
    "HierarchicalF",
    "RegatheredF",
    "DEFAULT_EPS",
    "DEFAULT_ELEMENTS",
]
