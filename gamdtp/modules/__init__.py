"""Encoders, edge builders, backbone, stages and heads of the GAMDTP network.

==========================  =========================================================================
module                      what it holds
==========================  =========================================================================
``geometry``                relative poses ``[d, phi, psi]``, rotations, local <-> global frames
``embeddings``              eq. 3-4 encoders (agents, lanes, lane pieces) and the relative edge MLP
``map_encoder``             lane pieces -> lanes -> lanes (multi-hop) attention
``edges``                   sparse edge sets (radius search / index arithmetic) and Mamba orders
``backbone``                N_rep x [Agent GAM -> Historical Prediction GAM -> Mode GAM] + Mamba block
``mamba_block``             Mamba2 layers run along node sequences
``stage``                   :class:`PredictionStage`, used for the proposal and for the refinement
``heads``                   refinement anchor, proposal embedding, mode-logit head
``quality``                 :class:`QualityScore` and the eq. 9 / Algorithm 1 target
==========================  =========================================================================

The assembled network is :class:`gamdtp.network.GAMDTP`; its losses are in :mod:`gamdtp.losses`.
"""

from gamdtp.modules.backbone import GAMBackbone
from gamdtp.modules.map_encoder import MapEncoder
from gamdtp.modules.quality import QualityScore, quality_score_target
from gamdtp.modules.stage import PredictionStage

__all__ = ["GAMBackbone", "MapEncoder", "PredictionStage", "QualityScore", "quality_score_target"]
