r"""Physics baselines that run through the same CLI, metrics and writers as GAMDTP.

``gamdtp validate --config configs/<dataset>.yaml --model gamdtp.baselines.ConstantVelocity``.
Each predicts one mode (probability 1) from the current step :math:`t_0`, with the future step
times :math:`\tau_f = f \cdot \Delta t` (``dt`` seconds, f = 1..F):

* :class:`ConstantVelocity`: :math:`p_f = p_{t_0} + \tau_f v`, where ``v`` is the velocity at
  :math:`t_0` (``velocity="vector"``) or the speed at :math:`t_0` along the heading at :math:`t_0`
  (``velocity="heading"``, robust to sideways velocity noise).
* :class:`ConstantAcceleration`: :math:`p_f = p_{t_0} + \tau_f v + \tfrac12 \tau_f^2 a` with
  :math:`a = (v_{t_0} - v_{t_0 - w}) / (w \Delta t)` over the last ``window`` steps (zero where the
  agent was not visible then); with ``velocity="heading"`` the motion stays on the heading direction
  and only the speed changes: :math:`s_f = \max(0, s + a_s \tau_f)` integrated exactly.

Agents that are not visible at :math:`t_0` get zeros (they are never evaluated nor submitted).
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor
from torch_geometric.data import HeteroData

from gamdtp.model import ForecastingModule

Velocity = Literal["vector", "heading"]


class _PhysicsBaseline(ForecastingModule):
    def __init__(
        self,
        dataset: str = "av2",
        num_historical_steps: int = 50,
        num_future_steps: int = 60,
        dt: float = 0.1,
        velocity: Velocity = "vector",
        submission_yaw: str = "smoothed",
        eval_agents: str = "current",
    ) -> None:
        super().__init__(dataset, num_historical_steps, num_future_steps, submission_yaw, eval_agents)
        if velocity not in ("vector", "heading"):
            raise ValueError(f"velocity must be 'vector' or 'heading', got {velocity!r}")
        self.dt = dt
        self.velocity_mode = velocity

    def _current_state(self, data: HeteroData) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Position [N, 2], velocity [N, 2], heading [N] and visibility [N] at the current step."""
        agent, t0 = data["agent"], self.num_historical_steps - 1
        return agent.position[:, t0], agent.velocity[:, t0], agent.heading[:, t0], agent.visible_mask[:, t0]

    def _times(self, like: Tensor) -> Tensor:
        return torch.arange(1, self.num_future_steps + 1, dtype=like.dtype, device=like.device) * self.dt  # [F]

    def _finish(self, trajectories: Tensor, visible: Tensor) -> tuple[Tensor, Tensor]:
        trajectories = trajectories * visible.view(-1, 1, 1)  # [N, F, 2]
        probabilities = trajectories.new_ones(trajectories.size(0), 1)  # [N, 1]
        return trajectories[:, None], probabilities  # [N, 1, F, 2], [N, 1]

    def configure_optimizers(self) -> None:
        raise RuntimeError(f"{type(self).__name__} has no parameters to fit: use `gamdtp validate|test|predict`")


class ConstantVelocity(_PhysicsBaseline):
    """Constant-velocity extrapolation (see the module docstring)."""

    def forecast(self, data: HeteroData) -> tuple[Tensor, Tensor]:
        position, velocity, heading, visible = self._current_state(data)
        if self.velocity_mode == "heading":
            direction = torch.stack([heading.cos(), heading.sin()], dim=-1)  # [N, 2]
            velocity = velocity.norm(dim=-1, keepdim=True) * direction  # [N, 2]
        tau = self._times(position)  # [F]
        trajectories = position[:, None] + tau[None, :, None] * velocity[:, None]  # [N, F, 2]
        return self._finish(trajectories, visible)


class ConstantAcceleration(_PhysicsBaseline):
    """Constant-acceleration extrapolation over a ``window``-step acceleration estimate."""

    def __init__(
        self,
        dataset: str = "av2",
        num_historical_steps: int = 50,
        num_future_steps: int = 60,
        dt: float = 0.1,
        velocity: Velocity = "vector",
        window: int = 5,
        submission_yaw: str = "smoothed",
        eval_agents: str = "current",
    ) -> None:
        super().__init__(dataset, num_historical_steps, num_future_steps, dt, velocity, submission_yaw, eval_agents)
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        self.window = window

    def forecast(self, data: HeteroData) -> tuple[Tensor, Tensor]:
        agent = data["agent"]
        position, velocity, heading, visible = self._current_state(data)
        t0 = self.num_historical_steps - 1
        w = min(self.window, t0)
        tau = self._times(position)  # [F]
        if w == 0:
            earlier, earlier_visible = velocity, visible
        else:
            earlier, earlier_visible = agent.velocity[:, t0 - w], agent.visible_mask[:, t0 - w]
        span = max(w, 1) * self.dt
        if self.velocity_mode == "heading":
            speed = velocity.norm(dim=-1)  # [N]
            accel = (speed - earlier.norm(dim=-1)) / span * earlier_visible  # [N]
            # distance travelled with s(t) = max(0, s + a t): stops when the speed reaches zero
            stop = torch.where(accel < 0, -speed / accel.clamp(max=-1e-9), torch.full_like(speed, float("inf")))  # [N]
            t = torch.minimum(tau[None], stop[:, None])  # [N, F]
            distance = speed[:, None] * t + 0.5 * accel[:, None] * t.square()  # [N, F]
            direction = torch.stack([heading.cos(), heading.sin()], dim=-1)  # [N, 2]
            trajectories = position[:, None] + distance[..., None] * direction[:, None]  # [N, F, 2]
        else:
            accel = (velocity - earlier) / span * earlier_visible[:, None]  # [N, 2]
            trajectories = (
                position[:, None]
                + tau[None, :, None] * velocity[:, None]
                + 0.5 * tau.square()[None, :, None] * accel[:, None]
            )  # [N, F, 2]
        return self._finish(trajectories, visible)
