"""The public fits: :func:`fit_window` (rectangle or polygon, over loss scales),
:func:`refine_window` and :func:`fit_window_mc` (Monte Carlo over keyframe poses).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import numpy.typing as npt

from wsr_gtsam.config.schema import ShapeConfig
from wsr_gtsam.core.dots import FrameDots, place
from wsr_gtsam.core.shape.common import (
    _MAX_SEGMENT_RADIUS_M,
    WindowShape,
    _assign_to_edges,
    _numeric_jacobian,
    _prepare,
)
from wsr_gtsam.core.shape.polygon import (
    _poly_init,
    _poly_jacobian,
    _poly_outputs,
    _poly_residuals,
    _poly_shape,
)
from wsr_gtsam.core.shape.rectangle import (
    _rect_init,
    _rect_outputs,
    _rect_residuals,
    _rect_shape,
    _RectModel,
)
from wsr_gtsam.errors import EstimationError, InputError
from wsr_gtsam.types import FloatArray

log = logging.getLogger(__package__)  # the package's one logger, "wsr_gtsam.core.shape"


def _choose(
    rect: tuple[WindowShape, float] | None, poly: tuple[WindowShape, float] | None
) -> WindowShape:
    """Keep the rectangle unless the polygon's clipped RMS is clearly lower."""
    if rect is None and poly is None:  # pragma: no cover - callers raise earlier
        raise EstimationError("no outline")
    if poly is None:
        assert rect is not None
        return rect[0]
    if rect is None:
        return poly[0]
    if rect[1] <= 1.5 * poly[1] + 2e-4:
        return rect[0]
    return poly[0]


def _scale_levels(config: ShapeConfig) -> list[ShapeConfig]:
    """The configuration at each loss scale tried: ``loss_scale_m`` doubling up to the max.

    A drifted stage's outline is twisted: each lap lies a few cm off the last,
    edges are bands, not lines. At the nominal scale those bands fail the fit
    (most dots beyond 3 loss scales, an edge broken into parallel pieces); at the
    band's own width they are straight edges again. Scales grow with the
    segmentation neighbourhood and the thinning grid (half a loss scale).
    """
    levels = [config]
    k = 1.0
    while config.loss_scale_m * k * 2 <= config.max_loss_scale_m * (1 + 1e-9):
        k *= 2
        levels.append(
            replace(
                config,
                loss_scale_m=config.loss_scale_m * k,
                segment_radius_m=min(config.segment_radius_m * k, _MAX_SEGMENT_RADIUS_M),
            )
        )
    return levels


def _fit_at(xy: FloatArray, config: ShapeConfig, errors: list[str]) -> WindowShape | None:
    """The fit of ``config.kind`` (or the automatic choice) at one loss scale, or None."""
    rect = poly = None
    if config.kind in ("auto", "rectangle"):
        try:
            rect = _rect_shape(xy, _rect_init(xy, config), config)
        except EstimationError as exc:
            errors.append(f"rectangle: {exc}")
    if config.kind in ("auto", "polygon"):
        try:
            poly = _poly_shape(xy, _poly_init(xy, config), config)
        except EstimationError as exc:
            errors.append(f"polygon: {exc}")
    if rect is None and poly is None:
        return None
    return _choose(rect, poly)


def fit_window(
    dots_xy: npt.ArrayLike, config: ShapeConfig, *, order: npt.ArrayLike | None = None
) -> WindowShape:
    """The window outline through the frame dots ``(P, 2)`` (odom, m).

    ``order`` is an optional per-dot key along the trajectory (e.g. ray stamps);
    dots are sorted by it before the deterministic thinning to
    ``config.max_fit_dots``. ``config.kind`` forces a model; ``"auto"`` picks by
    residual. A drifted (twisted) outline is fitted at a coarser loss scale,
    doubled from ``loss_scale_m`` up to ``max_loss_scale_m`` until a closed
    outline fits; its ``rms_m`` then tells how twisted it is. Raises
    ``EstimationError`` saying what is missing when the dots outline no closed
    window at any scale (too few dots, an edge or corner without dots, edges
    that do not link up) — never a made-up rectangle.
    """
    xy = _prepare(dots_xy, config, order)
    errors: list[str] = []
    for level in _scale_levels(config):
        shape = _fit_at(xy, level, errors)
        if shape is not None:
            if level is not config:
                log.info("window fitted at loss scale %.3f m (twisted outline)", level.loss_scale_m)
            return shape
    # The nominal scale's reasons are the informative ones.
    n_first = 2 if config.kind == "auto" else 1
    raise EstimationError("; ".join(errors[:n_first]))


def refine_window(dots_xy: npt.ArrayLike, shape: WindowShape, config: ShapeConfig) -> WindowShape:
    """Refit ``shape`` (same kind and edges) to new dots, starting from it, at its loss scale."""
    xy = _prepare(dots_xy, config, None)
    if shape.loss_scale_m > config.loss_scale_m:
        config = replace(config, loss_scale_m=shape.loss_scale_m)
    if shape.kind == "rectangle":
        p = np.array(
            [
                shape.center[0],
                shape.center[1],
                shape.heading_rad,
                shape.sides_m[1] / 2,
                shape.sides_m[0] / 2,
            ]
        )
        return _rect_shape(xy, p, config)[0]
    c = shape.corners
    d = np.roll(c, -1, axis=0) - c
    phi = np.arctan2(d[:, 1], d[:, 0]) - np.pi / 2  # normal of edge i
    rho = c[:, 0] * np.cos(phi) + c[:, 1] * np.sin(phi)
    return _poly_shape(xy, np.stack([phi, rho], axis=1), config)[0]


def _pose_sensitivity(
    frame_dots: FrameDots, kps: FloatArray, shape: WindowShape, config: ShapeConfig
) -> tuple[FloatArray, FloatArray, FloatArray, Callable[[FloatArray], FloatArray]]:
    """Linearised response of the nominal fit to keyframe pose perturbations.

    Returns ``(Hinv, B, θ, outputs)`` (``outputs(θ)``: sides, then corners). The
    fit's parameters move by ``δθ = −Hinv · Σ_k B_k ξ_k`` for tangent perturbations
    ``ξ_k`` of the keyframes,
    with ``H = Σ w_i J_iᵀJ_i`` (Cauchy IRLS weights ``w_i`` at the solution, dots on
    the nominal fit's edges) and ``B_k = Σ_{i∈k} w_i J_iᵀ (∂r_i/∂p_i) (∂p_i/∂ξ_k)``:
    the implicit-function derivative of the robust fit, on the nominal association.
    """
    xy = place(frame_dots, kps)
    scale = config.loss_scale_m
    edge_of = _assign_to_edges(xy, shape.corners)[0]
    if shape.kind == "rectangle":
        theta = np.array(
            [
                shape.center[0],
                shape.center[1],
                shape.heading_rad,
                shape.sides_m[1] / 2,
                shape.sides_m[0] / 2,
            ]
        )
        outputs: Callable[[FloatArray], FloatArray] = _rect_outputs

        def resid(t: FloatArray) -> FloatArray:
            return _rect_residuals(t, xy, edge_of)

        J = _RectModel(xy, edge_of).jacobian(theta)  # (P, 5)
        c, sn = np.cos(theta[2]), np.sin(theta[2])
        # ∂r/∂p per edge of _rect_residuals: 0: −v, 1: +u, 2: +v, 3: −u
        normals = np.array([[sn, -c], [c, sn], [-sn, c], [-c, -sn]])
        n_i = normals[edge_of]
    else:
        cc = shape.corners
        d = np.roll(cc, -1, axis=0) - cc
        phi = np.arctan2(d[:, 1], d[:, 0]) - np.pi / 2
        rho = cc[:, 0] * np.cos(phi) + cc[:, 1] * np.sin(phi)
        theta = np.stack([phi, rho], axis=1).ravel()
        outputs = _poly_outputs

        def resid(t: FloatArray) -> FloatArray:
            return _poly_residuals(t, xy, edge_of)

        J = _poly_jacobian(theta.reshape(-1, 2), xy, edge_of)  # (P, 2M)
        n_i = np.stack([np.cos(phi[edge_of]), np.sin(phi[edge_of])], axis=1)
    r = resid(theta)
    w = 1.0 / (1.0 + (r / scale) ** 2)  # Cauchy IRLS weight
    H = (J * w[:, None]).T @ J
    # ∂p/∂ξ for p = T_k ⊕ o, ξ = (vx, vy, ω) in the keyframe's body frame: R_k [I | ω×o]
    th = kps[frame_dots.keyframe, 2]
    ck, sk = np.cos(th), np.sin(th)
    o = frame_dots.offset
    nb = np.stack([ck * n_i[:, 0] + sk * n_i[:, 1], -sk * n_i[:, 0] + ck * n_i[:, 1]], axis=1)
    g = np.stack([nb[:, 0], nb[:, 1], -nb[:, 0] * o[:, 1] + nb[:, 1] * o[:, 0]], axis=1)
    per_dot = (J * w[:, None])[:, :, None] * g[:, None, :]  # (P, n, 3)
    B = np.zeros((len(kps), len(theta), 3))
    np.add.at(B, frame_dots.keyframe, per_dot)
    return np.asarray(np.linalg.pinv(H), dtype=np.float64), B, theta, outputs


def fit_window_mc(
    frame_dots: FrameDots,
    keyframe_poses: npt.ArrayLike,
    covariances: npt.ArrayLike,
    config: ShapeConfig,
    *,
    seed: int = 0,
) -> WindowShape:
    """``fit_window`` on the placed dots, with σ from the fit plus the keyframe pose marginals.

    ``covariances`` (N, 3, 3) are the keyframes' marginal covariances in the Pose2
    tangent space (GTSAM convention: body-frame x, y, θ). The pose part is
    propagated *linearly* instead of by refits: the robust fit's parameters
    respond to a keyframe perturbation ``ξ_k`` by ``δθ = −H⁻¹ Σ_k B_k ξ_k``
    (``_pose_sensitivity``: implicit-function theorem at the solution, the nominal
    edge association kept, Cauchy weights frozen), so with keyframes independent
    ``Cov θ = H⁻¹ (Σ_k B_k Σ_k B_kᵀ) H⁻¹``, mapped to sides and corners by their
    Jacobian; σ² = σ²_fit + that. It is what a Monte-Carlo of small pose draws
    over the same association converges to (``tests/core/test_shape.py`` holds
    it to one), at the cost of one Jacobian instead of ``N`` refits. Like that
    Monte-Carlo it ignores the keyframes' correlation, so slow drift is
    under-represented. ``config.monte_carlo_samples < 2`` turns the pose part off;
    ``seed`` is kept for callers and unused (the result is deterministic).
    """
    del seed
    kps = np.asarray(keyframe_poses, dtype=np.float64)
    covs = np.asarray(covariances, dtype=np.float64)
    if covs.shape != (len(kps), 3, 3):
        raise InputError(f"pose covariances: expected ({len(kps)}, 3, 3), got {covs.shape}")
    if not np.all(np.isfinite(covs)):
        raise InputError("pose covariances: NaN or inf")
    shape = fit_window(place(frame_dots, kps), config, order=frame_dots.stamps_ns)
    if config.monte_carlo_samples < 2:
        return shape
    scale_cfg = replace(config, loss_scale_m=shape.loss_scale_m or config.loss_scale_m)
    Hinv, B, theta, outputs = _pose_sensitivity(frame_dots, kps, shape, scale_cfg)
    sym = 0.5 * (covs + np.transpose(covs, (0, 2, 1)))
    M = np.einsum("kni,kij,kmj->nm", B, sym, B)
    cov_theta = Hinv @ M @ Hinv.T
    G = _numeric_jacobian(outputs, theta)
    var = np.maximum(np.diag(G @ cov_theta @ G.T), 0.0)
    m = len(shape.sides_m)
    return replace(
        shape,
        sides_std_m=np.sqrt(shape.sides_std_m**2 + var[:m]),
        corners_std_m=np.sqrt(shape.corners_std_m**2 + var[m:].reshape(-1, 2)),
        uncertainty_method="fit+linearised_pose_marginals",
    )
