# @package _global_
# The recipe's lab: candidates N x horizon H, every combination (16 cells); K = elite_fraction x N.
# Largest cells first, so that parallel workers finish at about the same time.
hydra:
  sweeper:
    params:
      planner.num_candidates: 2000,500,200,50
      planner.horizon: 15,10,5,2
