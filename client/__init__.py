"""occdiff.client: the robot-side half: occupancy map, merging, frontiers, transports and the online
loop. Light: imports shared, numpy, scipy (never torch, never the server)."""
