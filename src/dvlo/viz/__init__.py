"""Plots a person reads: trajectories and the KITTI error curves (matplotlib, Agg, no pyplot state)."""

from dvlo.viz.trajectory_plots import plot_trajectories

__all__ = ["plot_trajectories"]
