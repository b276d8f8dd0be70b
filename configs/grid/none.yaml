# @package _global_
# No grid of its own: only the sweeps given on the command line (planner.momentum=0,0.1,0.5 ...), on the cell's
# planner (the run's own, or planner=<name>'s).
