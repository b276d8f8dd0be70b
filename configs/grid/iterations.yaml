# @package _global_
# The cell's planner (the run's own, or planner=<name>'s) at iterations 10, 5, 3, 2, 1 with N=500 candidates and
# K = elite_fraction x N = 50 elites, against random shooting: the same 500 candidates sampled once, the best
# sequence executed, no refinement (planner=random_shooting, one extra cell). Both plan with H=10: the longest
# horizon of the N x H grid within the Pendulum model's recommended horizon (11); at H=5 no planner on Pendulum
# sees far enough to swing up, so every cell would score alike. planner.<setting>= on the command line wins for
# both (planner.num_candidates=200: 200 candidates each).
grid_planner:
  horizon: 10
  num_candidates: 500
  top_k: null             # dropped for random shooting, which keeps no elites
hydra:
  sweeper:
    params:
      planner.iterations: 10,5,3,2,1
    extra_cells:
      - [planner=random_shooting]
