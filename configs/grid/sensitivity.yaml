# @package _global_
# The recipe's lab: candidates N x horizon H, every combination (16 cells), of the cell's planner (the run's own,
# or planner=<name>'s); K = elite_fraction x N elites at every N (top_k: null), whatever K the run planned with.
# Largest cells first, so that parallel workers finish at about the same time.
grid_planner:
  top_k: null
hydra:
  sweeper:
    params:
      planner.num_candidates: 2000,500,200,50
      planner.horizon: 15,10,5,2
