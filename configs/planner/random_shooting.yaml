# Random shooting: one round of sampled sequences, execute the best one. No refinement.
name: random_shooting
horizon: 5
num_candidates: 500
top_k: 1
iterations: 1
momentum: 0.0
gamma: 0.99
init_std: 1.0
min_std: 0.01
warm_start: false
return_best: true
terminal_value: false
dtype: float32            # imagination precision: float32 | bfloat16 (faster on CPUs with bf16 units)
