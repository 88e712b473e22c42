"""What streaming inference carries from one frame to the next (used by :mod:`gamdtp.streaming`).

The network is causal along time, and only three kinds of layer read earlier steps:

* **Mamba2 along time** (the temporal branch of the two context GAM layers and of every Historical
  Prediction GAM layer, the final Mamba block, the quality score): their recurrent caches
  ``(conv_state, ssm_state)``, one per agent slot and mode;
* **Historical Prediction GAM attention** (a query reads the queries of the same agent and mode at
  ``t - W_p .. t - 1``): the *inputs* of every such layer at the earlier frames, and the poses and
  times of those queries (for the edge features);
* **agent history attention** (``t - W_h .. t``): the agent-state embeddings, poses and times of
  the earlier frames (kept by :class:`gamdtp.streaming.StreamingPredictor` itself).

Everything else (agent GAM along the agents of one step, mode GAM, lanes, heads) only mixes nodes of
the same step. A :class:`StreamMemory` is the view of one frame on those caches: the layers call
:meth:`mamba_state` / :meth:`set_mamba_state` and :meth:`with_history`; ``memory=None`` everywhere
is the full (batched over all steps) forward pass.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from gamdtp.layers.mamba2 import Mamba2, Mamba2State


@dataclass
class StreamMemory:
    """Caches of one scene, seen from the current frame.

    Attributes:
        num_slots: ``N * K`` recurrent slots (agent slot ``n``, mode ``k`` -> ``n * K + k``).
        slots: ``[Q_t]`` the slot of every query of the current frame, in query order.
        earlier: the records of the earlier frames a Historical Prediction layer reads (oldest
            first, at most ``W_p``), each a dict ``key -> [rows of that frame, ...]``.
        record: the current frame's record, filled by :meth:`with_history`.
        states: the Mamba2 caches ``key -> (conv [N*K, ...], ssm [N*K, ...])``, updated in place of
            the dict (the tensors are replaced, never modified).
        prefix: prepended to every key (one prefix per stage, see :meth:`scoped`).

    Keys name what they hold, never a position: ``"state.embedding"``, ``"proposal.rows.heading"``,
    ``"refinement.historical.layer1"``, ``"proposal.mamba_block.layer0"``, ``"quality"``, ...
    """

    num_slots: int
    slots: Tensor
    earlier: list[dict[str, Tensor]]
    record: dict[str, Tensor] = field(default_factory=dict)
    states: dict[str, Mamba2State] = field(default_factory=dict)
    prefix: str = ""

    def scoped(self, name: str) -> StreamMemory:
        """The same caches under the key prefix ``name.`` (one per stage)."""
        return StreamMemory(self.num_slots, self.slots, self.earlier, self.record, self.states, f"{self.prefix}{name}.")

    def mamba_state(self, key: str, mamba: Mamba2, like: Tensor) -> Mamba2State:
        """The caches of ``key`` for the current queries (zeros for a slot never seen)."""
        full = self.states.get(self.prefix + key)
        if full is None:
            full = mamba.allocate_state(self.num_slots, like.device, like.dtype)
            self.states[self.prefix + key] = full
        return full[0][self.slots], full[1][self.slots]

    def set_mamba_state(self, key: str, state: Mamba2State) -> None:
        conv, ssm = self.states[self.prefix + key]
        self.states[self.prefix + key] = (
            conv.index_copy(0, self.slots, state[0].to(conv.dtype)),
            ssm.index_copy(0, self.slots, state[1].to(ssm.dtype)),
        )

    def with_history(self, key: str, value: Tensor) -> Tensor:
        """The ``key`` rows of the earlier frames (oldest first) followed by ``value``; records ``value``.

        A frame in which no agent was visible ran no layer and has no rows (no ``key``)."""
        key = self.prefix + key
        self.record[key] = value
        return torch.cat([frame[key] for frame in self.earlier if key in frame] + [value])


def run_mamba_streaming(layer: nn.Module, x: Tensor, memory: StreamMemory, key: str) -> Tensor:
    """One step of a Mamba2 ``layer`` for the current queries ``x [Q_t, D]`` from their cached states."""
    y, state = layer.step(x, memory.mamba_state(key, layer, x))  # [Q_t, D]
    memory.set_mamba_state(key, state)
    return y
