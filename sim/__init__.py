"""occdiff.sim: procedural worlds, map loaders, simulated LiDAR, trajectories and datasets."""
