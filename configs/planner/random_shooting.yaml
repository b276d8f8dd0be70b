# Random shooting: one round of sampled sequences, execute the best one. No refinement.
name: random_shooting
horizon: 5
num_candidates: 500
top_k: 1
iterations: 1
momentum: 0.0
gamma: 0.99
init_std: auto            # initial std of the sampling Gaussian (continuous actions; auto: 1.0)
min_std: auto             # std floor after each refit (continuous actions; auto: 0.01)
min_prob: auto            # probability floor of each action after each refit (discrete actions; auto: 0.1 / n)
warm_start: false
return_best: true
terminal_value: false
dtype: float32            # imagination precision: float32 | bfloat16 (faster on CPUs with bf16 units)
