"""Plots of scenes and predictions (matplotlib, optional: ``pip install 'gamdtp[viz]'``).

* :func:`plot_scenario`: one scene on one ``Axes`` (map, agents, ground truth, predicted modes).
* :func:`plot_scenarios`: a grid of scenes in one ``Figure``.
* ``gamdtp plot`` (:mod:`gamdtp.viz.cli`): draws named scenarios of a raw split, with a model's
  predictions, into PNG files.
"""

from gamdtp.viz.plot import default_agent, joint_probabilities, mode_alphas, plot_scenario, plot_scenarios

__all__ = ["default_agent", "joint_probabilities", "mode_alphas", "plot_scenario", "plot_scenarios"]
