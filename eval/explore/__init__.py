"""Exploration in simulation, measured: one run (``occdiff explore``) and the comparison of gain variants
(``occdiff eval explore``) with coverage curves, trajectories and a report.

- :mod:`~occdiff.eval.explore.world`: a building with its start, LiDAR and truth (collisions, coverage).
- :mod:`~occdiff.eval.explore.runs`: one run, scored.
- :mod:`~occdiff.eval.explore.serving`: the predictor (none, in-process, any server).
- :mod:`~occdiff.eval.explore.compare`: the comparison; :mod:`~occdiff.eval.explore.report`: its report.
- :mod:`~occdiff.eval.explore.command`: ``occdiff explore``.
"""
