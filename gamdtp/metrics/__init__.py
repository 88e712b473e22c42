"""Official motion-forecasting metrics as torchmetrics classes (DDP-safe float64 sum / int64 count states).

Single-agent (Argoverse 1 / 2): :class:`MinADE`, :class:`MinFDE`, :class:`MissRate`,
:class:`BrierMinFDE` (+ the Argoverse 1 p-metrics :class:`BrierMinADE`, :class:`ProbMinADE`,
:class:`ProbMinFDE`, :class:`ProbMissRate`). Joint, one value per scene (INTERACTION multi-agent): :class:`MinJointADE`,
:class:`MinJointFDE`, :class:`MinJointMR`, :class:`CrossCollisionRate`,
:class:`ConsistentMinJointMR`, :class:`EgoCollisionRate`. Every metric's ``update`` takes
``(pred [N, K, F, 2], target [N, F, 2], prob [N, K] | None, valid_mask [N, F] | None)``; joint metrics
add keyword arguments (``batch`` and what their rule needs).

Always combine them with ``MetricCollection(..., compute_groups=False)``: the default compute
groups merge metrics whose states happen to be equal after the first update and then report wrong
values for all but one of them.
"""

from __future__ import annotations

from gamdtp._lazy import lazy_exports

# public name -> module; imported on first use, so that e.g. `gamdtp validate-submission` does not
# pay for Lightning and torchmetrics
_EXPORTS: dict[str, str] = {
    "AverageMetric": "gamdtp.metrics.base",
    "BrierMinADE": "gamdtp.metrics.single_agent",
    "BrierMinFDE": "gamdtp.metrics.single_agent",
    "ConsistentMinJointMR": "gamdtp.metrics.joint",
    "EgoCollisionRate": "gamdtp.metrics.joint",
    "CrossCollisionRate": "gamdtp.metrics.joint",
    "JointMetric": "gamdtp.metrics.joint",
    "MinADE": "gamdtp.metrics.single_agent",
    "MinFDE": "gamdtp.metrics.single_agent",
    "MinJointADE": "gamdtp.metrics.joint",
    "MinJointFDE": "gamdtp.metrics.joint",
    "MinJointMR": "gamdtp.metrics.joint",
    "MissRate": "gamdtp.metrics.single_agent",
    "ProbMinADE": "gamdtp.metrics.single_agent",
    "ProbMinFDE": "gamdtp.metrics.single_agent",
    "ProbMissRate": "gamdtp.metrics.single_agent",
    "SelectedModeMetric": "gamdtp.metrics.single_agent",
    "interaction_miss": "gamdtp.metrics.joint",
    "longitudinal_threshold": "gamdtp.metrics.joint",
}

__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, globals(), _EXPORTS)
