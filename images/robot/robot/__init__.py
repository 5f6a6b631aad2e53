"""robot: the robot space, with the planner of the thesis' chapter 3 as its brain."""
