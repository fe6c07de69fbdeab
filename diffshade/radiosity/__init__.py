"""Radiosity: diffuse interreflection as a differentiable linear solve.

The energy balance ``B_i = W_i + rho_i sum_j F_ij B_j``, i.e.
``(I - diag(rho) F) B = W`` with emission ``W = pi L_e``:

- ``make_patches`` splits the scene's surfaces into patches (the accuracy knob);
- ``form_factor(a, b)`` (public contract) and ``point_to_polygon`` are Lambert's
  contour formula; ``form_factor_matrix`` builds ``F`` with visibility (or by
  hemicubes) through the geometry stage's ray back-ends;
- ``solve`` runs one of five solver objects (``Direct``, ``Jacobi``, ``GaussSeidel``,
  ``Progressive``, ``CG``; their names are shorthands), differentiable by implicit
  differentiation;
- ``prepare(scene)`` does all of the geometry once and returns a renderer of
  ``scene.params`` (``render(scene, method="radiosity")``, ``fit(..., method="radiosity")``).

Neighbours: render.py, fit.py, visibility.py (rays), mitsuba/ (Cornell box references).
"""

from ._form_factors import FormFactorInfo, form_factor, form_factor_matrix, point_to_polygon
from ._patches import Patches, locate, make_patches, vertex_average
from ._render import RadiosityRenderer, RadiosityTimings, prepare
from ._solve import CG, AbstractSolver, Direct, GaussSeidel, Jacobi, Progressive, as_solver
from ._solve import METHODS as SOLVER_METHODS
from ._solve import SolveConvergenceError, SolveConvergenceWarning, SolveInfo, solve

__all__ = [
    "form_factor",
    "form_factor_matrix",
    "point_to_polygon",
    "FormFactorInfo",
    "Patches",
    "make_patches",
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
    "RadiosityRenderer",
    "RadiosityTimings",
]
