"""GTSAM's Levenberg–Marquardt loop driven from Python, for graphs of Python factors.

Inside ``gtsam.LevenbergMarquardtOptimizer`` every call of a Python
``CustomFactor`` receives the optimizer's own ``Values``, which the Python
binding copies whole for each call: over a whole drive's window graph that is
a copy of every keyframe per block factor, quadratic in the drive. Here the
same iteration — linearise, damp with ``λ·I`` on every variable, solve,
accept the step when the nonlinear cost falls by at least
``minModelFidelity`` of the linear model's fall, else raise ``λ`` — runs in
Python on Python-owned ``Values``, which the binding passes without a copy.
The settings (initial ``λ``, its factor and bounds, the error tolerances,
the iteration limit) are those of the ``gtsam.LevenbergMarquardtParams``
given, with a fixed ``λ`` factor and no diagonal damping (GTSAM's defaults).
One stopping rule is added (``step_tol``): the solve ends after an accepted
step whose size ``s`` (its largest entry) predicts a next step
``s² / _STEP_SCALE`` of at most ``step_tol``: the answer has stopped changing
at that level. This saves the last linearisation, which GTSAM's error
tolerances need only to see that the error stopped falling. Without robust
noise models the starting error is the first linearisation's at zero step
(docs/design.md, "Stopping the window graph's LM"), one pass of the factors fewer.
"""

from __future__ import annotations

import math

import gtsam
import numpy as np

_MIN_MODEL_FIDELITY = 1e-3  # GTSAM's LevenbergMarquardtParams.minModelFidelity
# Near the minimum the next step after one of size s is at most about s² / _STEP_SCALE
# (Gauss–Newton's quadratic convergence; the window graph's steps keep well inside
# this scale, m: docs/design.md, "Stopping the window graph's LM")
_STEP_SCALE = 0.1


def levenberg_marquardt(
    graph: gtsam.NonlinearFactorGraph,
    initial: gtsam.Values,
    params: gtsam.LevenbergMarquardtParams,
    step_tol: float = 0.0,
) -> tuple[gtsam.Values, int]:
    """Minimise ``graph`` from ``initial`` as GTSAM's LM does; the solution and its iterations.

    ``step_tol`` (each variable's tangent unit: m, rad, m⁻¹ …; 0: off): stop
    once the next step is predicted to be at most this (module doc).
    Raises what GTSAM's linear solve raises when even the largest ``λ``
    leaves the system indeterminate.
    """
    ordering = gtsam.Ordering.ColamdNonlinearFactorGraph(graph)
    dims = [(int(q), _dim(initial, int(q))) for q in initial.keys()]  # noqa: SIM118
    # a variable no factor names (held for a later stage) gets only its damping term:
    # it must be in the ordering too, or every solve fails as indeterminate
    in_graph = {int(q) for q in graph.keyVector()}
    for q, _ in dims:
        if q not in in_graph:
            ordering.push_back(q)
    values = initial
    zero = gtsam.VectorValues()
    for q, d in dims:
        zero.insert(q, np.zeros(d))
    # without robust noise models the linearisation's error at zero is the graph's error:
    # the first iteration's linearisation then gives it without one more pass of the factors
    linear: gtsam.GaussianFactorGraph | None = None
    if _gaussian(graph):
        linear = graph.linearize(values)
        error = linear.error(zero)
    else:
        error = graph.error(values)
    lam, factor = params.getlambdaInitial(), params.getlambdaFactor()
    lam_lo, lam_hi = params.getlambdaLowerBound(), params.getlambdaUpperBound()
    rel_tol, abs_tol = params.getRelativeErrorTol(), params.getAbsoluteErrorTol()
    err_tol = params.getErrorTol()
    iterations = 0
    if error <= err_tol:
        return values, 0
    # the damping's pieces by tangent dimension, made once
    eye = {d: np.eye(d) for _, d in dims}
    nil = {d: np.zeros(d) for _, d in dims}
    unit = {d: gtsam.noiseModel.Unit.Create(d) for _, d in dims}
    while True:
        before = error
        if linear is None:
            linear = graph.linearize(values)
        old_linear = linear.error(zero)
        small = False
        while True:  # raise λ until a step makes progress
            damped = gtsam.GaussianFactorGraph()
            damped.push_back(linear)
            s = math.sqrt(lam)
            scaled = {d: s * e for d, e in eye.items()}
            for q, d in dims:
                damped.add(q, scaled[d], nil[d], unit[d])
            accepted = stop = False
            try:
                delta = damped.optimize(ordering)
                solved = True
            except RuntimeError:  # an indeterminate system: damp more
                solved = False
            if solved:
                linear_change = old_linear - linear.error(delta)
                if linear_change >= 0:
                    new_values = values.retract(delta)
                    new_error = graph.error(new_values)
                    if linear_change > np.finfo(float).eps * old_linear:
                        fidelity = (error - new_error) / linear_change
                        accepted = fidelity > _MIN_MODEL_FIDELITY
                    else:
                        stop = True  # the model cannot improve: no larger λ will
            if accepted:
                step = float(np.max(np.abs(delta.vector())))
                small = bool(step_tol > 0 and step**2 / _STEP_SCALE <= step_tol)
                values, error = new_values, new_error
                lam = max(lam_lo, lam / factor)
                iterations += 1
                break
            if stop:
                break
            lam *= factor
            if lam >= lam_hi:
                stop = True
                break
        linear = None
        if stop and not accepted:
            return values, iterations
        decrease = before - error
        if (
            iterations >= params.getMaxIterations()
            or small
            or error <= err_tol
            or (rel_tol and decrease / before <= rel_tol)
            or decrease <= abs_tol
            or not math.isfinite(before)
        ):
            return values, iterations


def _gaussian(graph: gtsam.NonlinearFactorGraph) -> bool:
    """No factor of ``graph`` has a robust noise model (its error is then ½‖whitened r‖²)."""
    for i in range(graph.size()):
        f = graph.at(i)
        if hasattr(f, "noiseModel") and isinstance(f.noiseModel(), gtsam.noiseModel.Robust):
            return False
    return True


def _dim(values: gtsam.Values, key: int) -> int:
    """Tangent dimension of ``key`` in the window graph (Pose2 or a vector)."""
    if chr(gtsam.Symbol(key).chr()) in "xw":
        return 3
    return int(np.asarray(values.atVector(key)).size)
