# Any gymnasium task with a flat Box observation and Box or Discrete actions (docs/envs.md):
#   python scripts/train.py env=gym env.id=MountainCarContinuous-v0
#   python scripts/train.py env=gym env.id=Acrobot-v1 planner.horizon=10
#   python scripts/train.py env=gym env.id=my_package.envs:MyTask-v0   # a task your package registers
# The observation size, the action space and its bounds come from the env itself; the episode length is
# gymnasium's time limit; observations and rewards are normalised from the collected data.
name: ${rssm_env_name:${env.id}}   # the run directory's and the logger group's name, from the id
id: ???                   # a gymnasium id (or <module>:<id>, importing the module that registers it)
max_episode_steps: ${rssm_time_limit:${env.id}}   # gymnasium's time limit of the id; set one for a task without
terminates: true          # the RSSM also learns when episodes end (an env that never ends early: it learns that)
oracle: null              # no known-dynamics model (model=oracle exists for pendulum and cartpole)
settings_for: null        # generic settings: for any id
