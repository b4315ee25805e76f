"""The ACC controller and where it drives: Follower, safety filter, simulation, SUMO, export, web."""
