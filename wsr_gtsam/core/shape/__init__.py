"""The window's shape from its frame dots (pure geometry, odom frame, metres).

Two models, both fitted under a robust loss (Cauchy, scale ``ShapeConfig.loss_scale_m``)
so that isolated dots and clutter do not pull them — the rectangle by Levenberg–Marquardt
with its analytic Jacobian (``_cauchy_lm``), the polygon's lines by closed-form IRLS:

* **rectangle** — centre, heading, two side lengths (5 parameters). Each dot is
  assigned to its nearest edge; its residual is its signed distance to that
  edge's line. Assignment and fit alternate until the assignment settles.
* **polygon** — any simple straight-edged outline. Edges are found by growing
  regions of dots whose local direction (PCA of neighbours) agrees and which lie
  on one line; pieces on one line are merged; edges are linked into a cycle by
  matching each edge end with the neighbouring edge whose line meets it nearest
  (this needs no trajectory order, so dots of the opposite frame seen across the
  window, which break that order, do no harm); corners are the intersections of
  neighbouring lines. Then all lines (angle φ, offset ρ: ``n(φ)·p = ρ``) are
  refined together on the dots assigned to them.

Robustness: the rectangle starts from the two heaviest peaks
of the dots' density across each axis (room walls 4 m away do not move it); a
drifted, twisted outline that fails at ``loss_scale_m`` is refitted at doubled
scales up to ``max_loss_scale_m``, where region growing gives way to consensus
bands (``_extract_lines``); inliers count by distance to the edge *segments*
and every rectangle corner must have dots near it, so no rectangle is made up
over an L.

``kind="auto"`` fits both and keeps the rectangle unless the polygon explains the
dots clearly better (clipped RMS residual, see ``_choose``).

Uncertainty (``uncertainty_method`` says which was used):

* ``"fit"`` — the parameter covariance of the robust fit, ``s²·(JᵀJ)⁻¹`` with the
  Jacobian at the solution and ``s²`` the inlier residual variance, propagated
  linearly to the sides and corners. It treats dots as independent, so it only
  measures how well the dots pin the outline, not pose error.
* ``"fit+monte_carlo(N)"`` (``fit_window_mc``) — in addition, N draws of every
  keyframe pose from its marginal covariance (independently per keyframe, in the
  Pose2 tangent space), the dots re-placed rigidly with their keyframes and the
  shape refitted; the sample variance of each side/corner is added to the fit's.
  Drawing keyframes independently ignores their correlation, so slow drift is
  under-represented.
"""

from wsr_gtsam.core.shape.around_path import fit_rectangle_around_path
from wsr_gtsam.core.shape.common import WindowShape
from wsr_gtsam.core.shape.common import _numeric_jacobian as _numeric_jacobian
from wsr_gtsam.core.shape.fit import fit_window, fit_window_mc, refine_window
from wsr_gtsam.core.shape.rectangle import _rect_residuals as _rect_residuals
from wsr_gtsam.core.shape.rectangle import _RectModel as _RectModel

# The three private names stay importable from here, as before the split: the
# rectangle's analytic Jacobian is tested against finite differences through them.
__all__ = [
    "WindowShape",
    "fit_rectangle_around_path",
    "fit_window",
    "fit_window_mc",
    "refine_window",
]
