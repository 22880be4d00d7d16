"""Solvers over the shared ``PoseGraph``: incremental iSAM2 and batch Levenberg–Marquardt.

The plain dense Gauss–Newton reference lives in ``plain.py`` (no GTSAM).
Covariances are marginals of the Pose2 tangent (x, y in the body frame of the
pose, θ), as GTSAM reports them.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import gtsam
import numpy as np

from wsr_gtsam.core.graph import (
    BetweenEdge,
    LoopEdge,
    PoseGraph,
    X,
    between_factor,
    loop_factors,
    pose_values,
    prior_factor,
    to_gtsam,
    values_to_poses,
)
from wsr_gtsam.errors import EstimationError
from wsr_gtsam.types import FloatArray

log = logging.getLogger(__name__)

_NEVER = 1 << 30  # an iSAM2 relinearizeSkip that no update count reaches


@dataclass(frozen=True)
class Solution:
    """A solver's answer: poses (N, 3), marginal covariances (N, 3, 3), and what it did."""

    poses: FloatArray
    covariances: FloatArray
    iterations: int
    error: float  # GTSAM's total error (½ Σ ‖whitened residual‖²), or J/2 for plain
    solver: str


class IncrementalSolver:
    """iSAM2 kept current as keyframes and loops arrive.

    Each ``add_*`` queues factors/values; ``update()`` hands them to iSAM2 — except a
    plain *leaf chain*: keyframes added by between edges off the chain end, touched by
    no other factor. Those are held back (``deferred``) until a loop or any other
    factor touches them, an estimate is read, or ``max_deferred`` accumulate.

    Why: in GTSAM 4.3 every ``ISAM2.update`` costs O(N) however small the change,
    because the temporary Bayes tree of the re-eliminated top is destroyed by a
    breadth-first walk (``BayesTree::~BayesTree``, GTSAM PR 1441) that also visits the
    orphaned subtrees already re-attached under it — i.e. the whole tree (65 % of
    the time of a 8,000-pose chain under ``perf``; ~1 ms per update at 10,000 poses).
    Holding the chain back is exact, not an approximation: a leaf chain contributes
    no information to the rest of the graph, so the MAP of the other poses is
    unchanged, and each held pose's MAP is the composition of its between
    measurements from the chain's anchor (zero residual). ``pose(k)`` answers so;
    everything else hands the chain over first (one iSAM2 update for all of it).
    """

    def __init__(
        self,
        relinearize_threshold: float = 0.1,
        relinearize_skip: int = 10,
        max_deferred: int = 500,
        qr: bool = False,
    ) -> None:
        """``relinearize_threshold``/``relinearize_skip`` as GTSAM's defaults (0.1, a
        check for relinearization every 10th time), with the skip counted in keyframes
        as well as updates: plain iSAM2 fed one keyframe per update checks every 10
        keyframes, and so does this one, although with the leaf chain held back one
        update can bring many. ``benchmarks/isam2_city.py`` measures both against
        plain iSAM2 and a check at every update (``skip = 1``).

        ``qr``: QR rather than Cholesky elimination, for the ``paper`` preset
        (``adjust.isam2_qr``). Its eq. 19 Σ is floored at ``adjust.eigen_floor``
        (σ ≈ 0.03 mm) in one or two directions while another is ~1.4 mm (cond(Σ) up to
        ~1e4), against a loop term of information 0.1: Cholesky squares that
        conditioning and throws "Indeterminant linear system" on long paper runs; QR
        works on the square-root factor and does not, at a higher cost per update.
        When Cholesky does throw, the solver rebuilds itself
        with QR from every factor so far and carries on (``n_fallbacks``)."""
        if max_deferred < 0:
            raise EstimationError(f"IncrementalSolver: max_deferred {max_deferred} < 0")
        if relinearize_skip < 1:
            raise EstimationError(f"IncrementalSolver: relinearize_skip {relinearize_skip} < 1")
        self._threshold = relinearize_threshold
        self._skip = relinearize_skip
        self.qr = qr
        self._isam = gtsam.ISAM2(self._params())
        self.max_deferred = max_deferred
        self._factors = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()
        # every factor and initial value handed to iSAM2, for the QR fall-back
        self._all_factors = gtsam.NonlinearFactorGraph()
        self._all_values = gtsam.Values()
        # held-back leaf chain: keyframes anchor+1 … n−1, their factors and guesses
        self._chain_factors: list[gtsam.BetweenFactorPose2] = []
        self._chain_rel: list[gtsam.Pose2] = []  # anchor⁻¹ ∘ x_k at the measurements
        self._anchor = -1  # last keyframe iSAM2 holds (−1: none)
        self.n = 0
        self.n_updates = 0  # update() calls that brought something new
        self.n_isam_updates = 0  # of which reached iSAM2
        self.n_fallbacks = 0  # Cholesky failures answered by a rebuild with QR
        self._seen = 0  # held-back keyframes at the last update()
        self._n_at_check = 0  # keyframes in iSAM2 at its last relinearization check
        self._updates_at_check = 0  # n_isam_updates then

    def _params(self) -> gtsam.ISAM2Params:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self._threshold)
        # the solver decides when to check (``_check_due``): iSAM2's own count is of
        # updates, and with the leaf chain held back an update may bring many keyframes
        params.relinearizeSkip = _NEVER
        if self.qr:
            params.factorization = gtsam.ISAM2Params.Factorization.QR
        return params

    @property
    def isam(self) -> gtsam.ISAM2:
        """The underlying iSAM2, with everything queued handed over first."""
        self.flush()
        return self._isam

    @isam.setter
    def isam(self, value: gtsam.ISAM2) -> None:
        self._isam = value

    @property
    def deferred(self) -> int:
        """Keyframes held back in the leaf chain (not yet in iSAM2)."""
        return len(self._chain_factors)

    def add_prior(self, graph: PoseGraph) -> None:
        """Prior on x0 and its initial value."""
        m = graph.prior_mean
        self._hand_over_chain()
        self._factors.add(prior_factor(graph))
        self._values.insert(X(0), gtsam.Pose2(m[0], m[1], m[2]))
        self.n = max(self.n, 1)

    def add_between(self, edge: BetweenEdge, initial_b: FloatArray | None = None) -> None:
        """Between factor a → b and the initial guess of the new vertex b.

        A held-back leaf does not need ``initial_b``: it enters iSAM2 at the anchor's
        value composed with the chain's measurements (``_hand_over_chain``). Without
        ``initial_b`` another vertex starts at a's current estimate composed with d, read
        only then."""
        factor = between_factor(edge)
        # a leaf off the chain end, with iSAM2 holding every keyframe before the chain
        leaf = (
            edge.a == self.n - 1
            and edge.b == self.n
            and self._anchor >= 0
            and self._anchor + self.deferred == self.n - 1
            and self._factors.size() == 0
            and self._values.size() == 0
        )
        if leaf:
            d = gtsam.Pose2(edge.d[0], edge.d[1], edge.d[2])
            self._chain_factors.append(factor)
            self._chain_rel.append(self._chain_rel[-1].compose(d) if self._chain_rel else d)
        else:
            self._hand_over_chain()
            self._factors.add(factor)
            if initial_b is None:
                d = gtsam.Pose2(edge.d[0], edge.d[1], edge.d[2])
                guess = self._current(edge.a).compose(d)
            else:
                guess = gtsam.Pose2(initial_b[0], initial_b[1], initial_b[2])
            self._values.insert(X(edge.b), guess)
        self.n = max(self.n, edge.b + 1)

    def _current(self, k: int) -> gtsam.Pose2:
        """Keyframe k's current value: queued guess, held-back chain or iSAM2 estimate."""
        if self._values.exists(X(k)):
            return self._values.atPose2(X(k))
        if self._chain_rel and self._anchor < k < self.n:
            a = self._isam.calculateEstimatePose2(X(self._anchor))
            return a.compose(self._chain_rel[k - self._anchor - 1])
        return self._isam.calculateEstimatePose2(X(k))

    def add_loop(self, edge: LoopEdge) -> None:
        self._hand_over_chain()
        for f in loop_factors(edge):
            self._factors.add(f)

    def add_factors(self, factors: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> None:
        """Any other factors/new variables (e.g. the frame-aware window terms)."""
        self._hand_over_chain()
        self._factors.push_back(factors)
        self._values.insert(values)

    def _hand_over_chain(self) -> None:
        """Move the held-back chain into the iSAM2 queue, each guess the anchor's value
        composed with the chain's measurements (zero between residual: the chain still
        adds no information to the rest).

        The anchor's value is its estimate when the coming update checks for
        relinearization, and its linearization point otherwise. Reading the estimate
        makes iSAM2 back-substitute every pending delta (``ISAM2::getDelta``); an update
        that checks does so anyway, so the read is free there, and between checks
        iSAM2 carries the anchor's pending delta over to the chain in the same update
        (exact to first order, the rest at the next check, as for any new variable).
        """
        if not self._chain_factors:
            return
        if self._check_due():
            a = self._isam.calculateEstimatePose2(X(self._anchor))
        else:
            a = self._isam.getLinearizationPoint().atPose2(X(self._anchor))
        for i, (f, r) in enumerate(zip(self._chain_factors, self._chain_rel, strict=True)):
            self._factors.add(f)
            self._values.insert(X(self._anchor + 1 + i), a.compose(r))
        self._chain_factors, self._chain_rel = [], []

    def _check_due(self) -> bool:
        """Whether the next iSAM2 update checks for relinearization: once ``skip``
        keyframes or ``skip`` updates have reached iSAM2 since the last check."""
        return (
            self.n - self._n_at_check >= self._skip
            or self.n_isam_updates - self._updates_at_check >= self._skip
        )

    def update(self, iterations: int = 1, force_relinearize: bool = False) -> None:
        """Hand the queued factors to iSAM2 (a held-back leaf chain stays held unless
        ``max_deferred`` is reached); extra iterations relinearize further."""
        if self._factors.size() or self._values.size() or self.deferred > self._seen:
            self.n_updates += 1
        if force_relinearize or self.deferred > self.max_deferred:
            self._hand_over_chain()
        self._seen = self.deferred
        if self._factors.size() == 0 and self._values.size() == 0 and not force_relinearize:
            return
        self._isam_update(iterations, force_relinearize)

    def flush(self) -> None:
        """Hand everything queued, held-back chain included, to iSAM2."""
        self._hand_over_chain()
        if self._factors.size() or self._values.size():
            self._isam_update(1, False)

    def _isam_update(self, iterations: int, force_relinearize: bool) -> None:
        factors, values = self._factors, self._values
        self._all_factors.push_back(factors)
        self._all_values.insert(values)
        self._factors = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()
        check = gtsam.ISAM2UpdateParams()
        check.force_relinearize = self._check_due() or self.n_isam_updates == 0
        if check.force_relinearize:
            self._n_at_check, self._updates_at_check = self.n, self.n_isam_updates
        self._guarded(lambda: self._isam.update(factors, values, check))
        self.n_isam_updates += 1
        self._anchor = self.n - 1
        self._seen = 0

        def again() -> None:
            p = gtsam.ISAM2UpdateParams()
            p.force_relinearize = True
            self._isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), p)

        for _ in range(iterations - 1):
            self._guarded(again)

    def _guarded(self, step: Callable[[], object]) -> None:
        """Run an iSAM2 step; on Cholesky's indeterminate-system error rebuild with QR."""
        try:
            step()
        except RuntimeError as exc:
            if self.qr or "ndetermina" not in str(exc):
                raise
            log.warning(
                "iSAM2: Cholesky found the system indeterminate (%s); rebuilding with QR",
                str(exc).strip().splitlines()[0],
            )
            self.qr = True
            self.n_fallbacks += 1
            self._isam = gtsam.ISAM2(self._params())
            self._isam.update(self._all_factors, self._all_values)
            again = gtsam.ISAM2UpdateParams()
            again.force_relinearize = True  # relinearize past the initial guesses
            self._isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), again)

    def pose(self, k: int) -> FloatArray:
        """Current estimate of keyframe k (cheap: one back-substitution path; a held-back
        keyframe is its anchor's estimate composed with the chain's measurements)."""
        if self._factors.size() or self._values.size():
            self.flush()  # (the chain is empty whenever something else is queued)
        # iSAM2's own estimate: a held-back leaf chain does not change it
        p = self._current(k)
        return np.array([p.x(), p.y(), p.theta()])

    def poses(self) -> FloatArray:
        """(N, 3) current estimate of every keyframe."""
        if self.n == 0:
            return np.zeros((0, 3))
        return values_to_poses(self.isam.calculateEstimate(), self.n)

    def marginal(self, k: int) -> FloatArray:
        """3×3 marginal covariance of keyframe k."""
        return np.asarray(self.isam.marginalCovariance(X(k)))

    def marginals(self) -> FloatArray:
        """(N, 3, 3) marginal covariances (costly on big graphs: on demand only)."""
        isam = self.isam
        return np.array([np.asarray(isam.marginalCovariance(X(k))) for k in range(self.n)]).reshape(
            -1, 3, 3
        )

    def converge(self, max_iterations: int = 20, tol: float = 1e-10) -> int:
        """Iterate iSAM2 to convergence; returns the iterations used.

        The live iSAM2 updates its solution only where it changed by more than the
        wildfire threshold (that is what keeps a step cheap), so its estimate can sit
        ~1 mm from the minimum. Here the accumulated factors are handed to a fresh
        iSAM2 with a zero wildfire threshold, started from the full back-substituted
        estimate, and relinearized until the poses stop moving. It then replaces the
        live one (later updates stay correct, just without the wildfire saving).
        """
        self.flush()
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(0.0)
        params.relinearizeSkip = 1
        params.setOptimizationParams(gtsam.ISAM2GaussNewtonParams(0.0))
        if self.qr:
            params.factorization = gtsam.ISAM2Params.Factorization.QR
        fresh = gtsam.ISAM2(params)
        fresh.update(self.isam.getFactorsUnsafe(), self.isam.calculateBestEstimate())
        self.isam = fresh
        prev = self.poses()
        for it in range(1, max_iterations + 1):
            p = gtsam.ISAM2UpdateParams()
            p.force_relinearize = True
            self.isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), p)
            cur = self.poses()
            if prev.size == 0 or np.max(np.abs(cur - prev)) < tol:
                return it
            prev = cur
        return max_iterations


LM_STEP_TOL = 1e-6  # m and rad: LM stops once no pose moves more than this in a step


def lm_until_still(
    opt: gtsam.LevenbergMarquardtOptimizer, max_iterations: int, step_tol: float = LM_STEP_TOL
) -> gtsam.Values:
    """Iterate ``opt`` until the largest tangent step of any variable is below ``step_tol``
    (m for translations, rad for headings) or ``max_iterations`` are done.

    The stop is on the answer, not on the cost: a cost tolerance tight enough for
    sub-0.01 mm answers on one graph spends iterations that move nothing on another,
    and a loose one stops early. What is left to move after a step below ``step_tol``
    is of that order or less (``benchmarks/lm_loops.py`` measures it against a 1e-14
    cost tolerance). An iteration that finds no better point also ends it.
    """
    prev = gtsam.Values(opt.values())  # a copy: values() refers to the optimizer's state
    for _ in range(max_iterations):
        opt.iterate()
        cur = gtsam.Values(opt.values())
        step = cur.localCoordinates(prev).vector()
        prev = cur
        if step.size == 0 or float(np.max(np.abs(step))) < step_tol:
            break
    return prev


def solve_lm(
    graph: PoseGraph,
    initial: FloatArray | None = None,
    *,
    covariances: bool = True,
    max_iterations: int = 100,
) -> Solution:
    """Batch Levenberg–Marquardt over the whole graph, started from the EKF estimates,
    until the poses stop moving (``lm_until_still``)."""
    if graph.n == 0:
        raise EstimationError("pose graph is empty: no keyframes")
    g, values = to_gtsam(graph)
    if initial is not None:
        values = pose_values(initial)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    opt = gtsam.LevenbergMarquardtOptimizer(g, values, params)
    try:
        result = lm_until_still(opt, max_iterations)
    except RuntimeError as e:
        raise EstimationError(f"pose adjustment (LM): {_first_line(e)}") from None
    poses = values_to_poses(result, graph.n)
    if covariances:
        try:
            m = gtsam.Marginals(g, result)
            rows = [m.marginalCovariance(X(k)) for k in range(graph.n)]
        except RuntimeError as e:
            raise EstimationError(f"pose adjustment (LM) marginals: {_first_line(e)}") from None
        covs = np.array(rows).reshape(-1, 3, 3)
    else:
        covs = np.full((graph.n, 3, 3), np.nan)
    return Solution(poses, covs, int(opt.iterations()), float(g.error(result)), "lm")


def _first_line(e: BaseException) -> str:
    """A GTSAM exception's message as one line (its text spans several)."""
    text = " ".join(str(e).split())
    return text if len(text) <= 200 else text[:197] + "..."
