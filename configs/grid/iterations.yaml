# @package _global_
# CEM iterations 1, 2, 3, 5, 10 (N=500, K=50) against random shooting: the same 500 candidates
# sampled once, the best sequence executed, no refinement (planner=random_shooting, one extra cell).
# H=10: the longest horizon of the N x H grid within this model's recommended horizon (11); at H=5 no
# planner on Pendulum sees far enough to swing up, so every cell would score alike.
planner:
  horizon: 10
hydra:
  sweeper:
    params:
      planner.iterations: 10,5,3,2,1
    extra_cells:
      - [planner=random_shooting]
