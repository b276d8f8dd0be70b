# One pass (the reference recipe): collect.episodes random episodes, train the world model train.epochs epochs,
# learn the terminal value (value.updates), then plan and evaluate. collect.planner_rounds adds rounds of the
# planner's own episodes before the value is learned.
name: one_pass
