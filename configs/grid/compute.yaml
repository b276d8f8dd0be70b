# @package _global_
# Planners against each other at equal compute: the cell's planner (with planner=cem: CEM's reference, N=500, 5
# iterations, 12,500 imagined model steps per control step at H=5, as docs/planners.md measured; without it the run's
# own planner), then each planner at about 1/25 of CEM's reference (~500 steps) and iCEM and MPPI at 1/100 (~125),
# each from its group's defaults with these settings. Add planner.terminal_value=true to plan with the run's learned
# value. The report (lab.png) draws return against imagined model steps with the Pareto front.
hydra:
  sweeper:
    params: {}
    extra_cells:
      - [planner=cem, planner.num_candidates=20, planner.top_k=2]
      - [planner=random_shooting, planner.num_candidates=100]
      - [planner=icem, planner.num_candidates=36, planner.top_k=4, planner.return_best=true]
      - [planner=mppi, planner.num_candidates=32, planner.top_k=4, planner.policy_prior=false]
      - [planner=cem_gradient, planner.num_candidates=16, planner.top_k=2]
      - [planner=gradient, planner.num_candidates=8]
      - [planner=icem, planner.num_candidates=10, planner.top_k=1, planner.return_best=true]
      - [planner=icem]    # the default iCEM (Pendulum's default planner): 1,145 steps; 1,305 with the value's actor
      - [planner=mppi, planner.num_candidates=8, planner.top_k=1, planner.policy_prior=false]
      - [planner=mppi]    # the default MPPI: 480 steps; 500 with the value's actor (4 of its 32 candidates)
