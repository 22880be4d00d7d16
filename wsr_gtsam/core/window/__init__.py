"""The window graph: keyframes, window, odometry calibration, gyro bias and mount in one graph.

Beyond the paper (the ``default`` preset; docs/design.md, The window graph).
One GTSAM factor graph holds the keyframe poses ``X_k`` (``Pose2``, odom), the
window (``model.py``), the odometry calibration ``C = (s_d, s_θ, c)``, the gyro
bias per ``bias_segment_s`` and scale, and the laser's mount errors; frame dots
pull the window's edges, raw odometry and gyro tie the keyframes.

The modules, in the order data flows through them:

* ``problem.py``  what a solve is given (dots anchored to keyframes, odometry edges, gyro);
* ``model.py``    the window's variables and the graph's keys;
* ``factors.py``  the CustomFactors and their error functions;
* ``assemble.py`` every rule the batch and the live refresh share (σ, weights,
  seeding, priors, the graph's factors and their order, association);
* ``batch.py``    the batch solve the pipeline runs (stages, rounds, marginals);
* ``live.py``     warm-started refreshes while driving (sliding window, summary);
* ``loops.py``    loops measured by aligning frame dots.

The cut differs from one module per concept in one place: association lives in
``assemble.py`` because both solvers run it per refresh with the same rule, and
the estimator glue (``problem_from_estimator``) in ``problem.py`` because it
only builds a problem.
"""

from wsr_gtsam.core.window.assemble import AssociationStats, associate
from wsr_gtsam.core.window.batch import (
    WindowGraphResult,
    initial_window,
    solve_for_estimator,
    solve_window_graph,
)
from wsr_gtsam.core.window.live import LiveWindowEstimate, LiveWindowGraph
from wsr_gtsam.core.window.loops import find_loop_candidates, measure_loop, measure_loops
from wsr_gtsam.core.window.model import PolygonModel, RectangleModel, WindowModel
from wsr_gtsam.core.window.problem import (
    AnchoredDots,
    GyroData,
    LoopMeasurement,
    OdometryEdge,
    WindowProblem,
    anchor_ray_dots,
    gyro_data,
    odometry_edges,
    problem_from_estimator,
    problem_of_run,
)

__all__ = [
    "AnchoredDots",
    "AssociationStats",
    "GyroData",
    "LiveWindowEstimate",
    "LiveWindowGraph",
    "LoopMeasurement",
    "OdometryEdge",
    "PolygonModel",
    "RectangleModel",
    "WindowGraphResult",
    "WindowModel",
    "WindowProblem",
    "anchor_ray_dots",
    "associate",
    "find_loop_candidates",
    "gyro_data",
    "initial_window",
    "measure_loop",
    "measure_loops",
    "odometry_edges",
    "problem_from_estimator",
    "problem_of_run",
    "solve_for_estimator",
    "solve_window_graph",
]
