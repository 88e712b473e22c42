"""Official motion-forecasting metrics as torchmetrics classes (DDP-safe float64 sum / int64 count states).

Single-agent (Argoverse 1 / 2): :class:`MinADE`, :class:`MinFDE`, :class:`MissRate`,
:class:`BrierMinFDE`. Joint, one value per scene (INTERACTION multi-agent): :class:`MinJointADE`,
:class:`MinJointFDE`, :class:`MinJointMR`, :class:`CrossCollisionRate`,
:class:`ConsistentMinJointMR`. Every metric's ``update`` takes
``(pred [N, K, F, 2], target [N, F, 2], prob [N, K] | None, valid_mask [N, F] | None)``; joint metrics
add keyword arguments (``batch`` and what their rule needs).

Always combine them with ``MetricCollection(..., compute_groups=False)``: the default compute
groups merge metrics whose states happen to be equal after the first update and then report wrong
values for all but one of them.
"""

from gamdtp.metrics.base import AverageMetric
from gamdtp.metrics.joint import (
    ConsistentMinJointMR,
    CrossCollisionRate,
    JointMetric,
    MinJointADE,
    MinJointFDE,
    MinJointMR,
    interaction_miss,
    longitudinal_threshold,
)
from gamdtp.metrics.single_agent import BrierMinFDE, MinADE, MinFDE, MissRate, SelectedModeMetric
from gamdtp.metrics.yaw import trajectory_yaw

__all__ = [
    "AverageMetric",
    "BrierMinFDE",
    "ConsistentMinJointMR",
    "CrossCollisionRate",
    "JointMetric",
    "MinADE",
    "MinFDE",
    "MinJointADE",
    "MinJointFDE",
    "MinJointMR",
    "MissRate",
    "SelectedModeMetric",
    "interaction_miss",
    "longitudinal_threshold",
    "trajectory_yaw",
]
