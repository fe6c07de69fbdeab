"""Material fitting: least squares of the shading stage against target images (optimistix).

``fit`` returns a ``FitResult`` (values, standard errors, diagnostics); ``plots``
draws its figures.
"""

from . import plots as plots
from ._fit import (
    DEFAULT_BOUNDS as DEFAULT_BOUNDS,
    PARAMETERS as PARAMETERS,
    SCAN_EXPONENTS as SCAN_EXPONENTS,
    SOLVERS as SOLVERS,
    FitResult as FitResult,
    fit as fit,
)
from .plots import convergence_figure as convergence_figure, coordinates as coordinates, demo_figure as demo_figure, residual_figure as residual_figure
