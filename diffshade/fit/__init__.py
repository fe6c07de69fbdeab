"""Material fitting: least squares of the shading stage against target images (optimistix).

``fit`` returns a ``FitResult`` (values, standard errors, diagnostics); ``plots``
draws its figures. The pieces: ``_names`` (parameter names), ``_maps`` (the
maps ``Sigmoid``, ``Softplus``, ``ScaledSimplex``), ``_problem`` (residuals,
pixels, weights), ``_start`` (the scans), ``_loop`` (the solver's steps),
``_uncertainty`` and ``_diagnostics`` (numbers and sentences), ``_result``.
"""

from . import plots as plots
from ._fit import fit as fit
from ._loop import MAX_RESTARTS as MAX_RESTARTS, SOLVERS as SOLVERS
from ._maps import AbstractMap as AbstractMap, ScaledSimplex as ScaledSimplex, Sigmoid as Sigmoid, Softplus as Softplus
from ._names import DEFAULT_BOUNDS as DEFAULT_BOUNDS, PARAMETERS as PARAMETERS
from ._result import FitResult as FitResult
from ._start import SCAN_EXPONENTS as SCAN_EXPONENTS, SCAN_PIXELS as SCAN_PIXELS
from .plots import convergence_figure as convergence_figure, coordinates as coordinates, demo_figure as demo_figure, residual_figure as residual_figure
