"""``FitResult``: what a fit found, how sure it is, and what it cost.

Its fields are the public contract of ``diffshade.fit`` (DESIGN.md): ``params``,
``stderr``, ``loss``, ``iterations``, ``seconds``, ``converged``, plus the
history, the diagnostics and the fitted scenes. ``as_dict`` is what
``diffshade fit --out`` writes.

Neighbours: _fit.py (builds it), plots.py (draws it), cli/ (writes it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .._validate import json_ready

__all__ = ["FitResult"]


@dataclass
class FitResult:
    """What ``fit`` found, how sure it is, and what it cost.

    Attributes:
        params: name -> fitted value (``np.ndarray`` (3,) for RGB values and
            attenuation's (c, l, q); ``float`` for n and grey values).
        stderr: name -> standard error, same shapes (``inf`` where the images do
            not determine the value: see ``diagnostics``).
        loss: mean squared weighted residual per pixel channel at the optimum
            (for the Huber loss, the mean of ``2 rho(r)``).
        iterations: solver steps taken (function and Jacobian evaluations).
        seconds: ``geometry`` (prepare), ``init`` (start and scan), ``compile``,
            ``solve`` (the iterations), ``uncertainty`` (Jacobian at the optimum)
            and ``total``.
        converged: the solver met its tolerance within ``max_steps``.
        history: one entry per step, ``{"step", "loss", "params"}`` (loss as in ``loss``).
        labels: the free coordinates, e.g. ``"kd[r]"``, ``"attenuation.c"``.
        correlation: (p, p) correlation matrix of those coordinates (rows and
            columns of undetermined coordinates are 0, with 1 on the diagonal).
        identifiable: every fitted value is determined by the images.
        diagnostics: one sentence per combination the images do not determine.
        condition: condition number of the column-scaled Jacobian at the optimum.
        conventions: the scale conventions this fit used (attenuation).
        start_loss: the loss at the scene's own values (``history[0]`` is the
            solver's start, after the exponent scan).
        sigma: the residual noise estimate ``s`` (in the weighted image units).
        scenes: the scenes with the fitted values in; ``images()`` renders them.
        retraces: how many times a ray-traced fit traced its tree again at an
            optimum and restarted there (``fit(method="raytrace")``); the other
            fields are those of the last round.
        render_info: with ``fit(render_rtol=)``, one ``render.RenderInfo`` per
            scene: the settings ``render(rtol=)`` chose at the optimum, with
            their error estimate (the fit rendered with the finest of them);
            empty otherwise.
    """

    params: dict
    stderr: dict
    loss: float
    iterations: int
    seconds: dict
    converged: bool
    history: list = field(repr=False)
    labels: list = field(repr=False)
    correlation: np.ndarray = field(repr=False)
    identifiable: bool = True
    diagnostics: list = field(default_factory=list)
    condition: float = 1.0
    conventions: list = field(default_factory=list)
    sigma: float = 0.0
    solver: str = ""
    residuals: int = 0
    start_loss: float = math.nan
    scenes: tuple = field(default=(), repr=False)
    renderers: tuple = field(default=(), repr=False)
    retraces: int = 0
    render_info: tuple = field(default=(), repr=False)

    @property
    def scene(self):
        """The (first) scene with the fitted values in."""
        return self.scenes[0]

    def images(self) -> list:
        """The fitted renders, one per target, from the fit's own geometry stage (no second ``prepare``)."""
        return [np.asarray(r(s.params)) for r, s in zip(self.renderers, self.scenes)]

    def as_dict(self) -> dict:
        """JSON-ready: colour values as ``[r, g, b]`` lists, non-finite numbers (inf standard errors) as ``None``."""
        return json_ready(
            {
                "params": self.params,
                "stderr": self.stderr,
                "loss": float(self.loss),
                "iterations": int(self.iterations),
                "seconds": self.seconds,
                "converged": bool(self.converged),
                "identifiable": bool(self.identifiable),
                "diagnostics": list(self.diagnostics),
                "conventions": list(self.conventions),
                "condition": self.condition,
                "sigma": self.sigma,
                "solver": self.solver,
                "residuals": int(self.residuals),
                "start_loss": self.start_loss,
                "history": [{"step": h["step"], "loss": float(h["loss"])} for h in self.history],
            }
        )

    def summary(self, truth=None) -> str:
        """A table of fitted values with standard errors (and the truth, if given)."""
        rows = []
        for name, value in self.params.items():
            v, e = np.atleast_1d(value), np.atleast_1d(self.stderr[name])
            t = None if truth is None or name not in truth else np.broadcast_to(np.asarray(truth[name], float), v.shape)
            for c in range(v.size):
                label = name if v.size == 1 else f"{name}[{'rgb'[c] if name.split('.')[-1] != 'attenuation' else 'clq'[c]}]"
                line = f"  {label:<28} {v[c]:>12.6g} +- {e[c]:<10.3g}"
                if t is not None:
                    rel = abs(v[c] - t[c]) / abs(t[c]) if t[c] != 0 else abs(v[c] - t[c])
                    line += f"  truth {t[c]:<10.6g} rel err {rel:.2e}"
                rows.append(line)
        head = (
            f"fit ({self.solver}): {'converged' if self.converged else 'NOT converged'} in {self.iterations} steps, "
            f"loss {self.loss:.3e}, {self.seconds.get('total', 0.0):.2f} s "
            f"(geometry {self.seconds.get('geometry', 0.0):.2f}, compile {self.seconds.get('compile', 0.0):.2f}, "
            f"solve {self.seconds.get('solve', 0.0):.3f})"
        )
        tail = [f"  ! {d}" for d in self.diagnostics] + [f"  note: {c}" for c in self.conventions]
        return "\n".join([head] + rows + tail)


