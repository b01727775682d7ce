"""flowtrack: vehicle trajectories from roadside magnetic-sensor detections.

Data flows one way: :mod:`flowtrack.io` reads and validates the contract's tables,
:mod:`flowtrack.layout` derives the road geometry, the trackers turn detections into tracks,
and :mod:`flowtrack.metrics` scores them against ground truth.
"""

__version__ = "0.1.0"
