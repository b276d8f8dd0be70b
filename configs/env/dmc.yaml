# A DeepMind Control Suite task from its state (docs/envs.md); needs the dmc extra: pip install -e ".[dmc]"
#   python scripts/train.py env=dmc env.domain=cartpole env.task=swingup schedule=online
#   python scripts/train.py env=dmc env.domain=reacher env.task=easy schedule=online
#   python scripts/train.py env=dmc env.domain=cup env.task=catch env.action_repeat=2
# The observation entries are concatenated into one vector; each action is repeated env.action_repeat env steps
# (the rewards summed), so an episode of 1,000 env steps is ceil(1000 / action_repeat) agent steps. Returns are
# the suite's (at most 1,000 per episode), comparable with the published ones at the same env steps.
defaults:
  - override /schedule@_global_.schedule: online   # the suite is judged by return against env steps
  - override /planner@_global_.planner: icem       # with the terminal value and its actor's proposals, as on Pendulum
name: ${rssm_env_name:${env.id}}
domain: cartpole          # cartpole | reacher | cup (ball_in_cup) | finger | cheetah | walker | ... (dm_control.suite)
task: swingup
id: ${rssm_dmc_id:${env.domain},${env.task}}   # dmc/<domain>-<task>
action_repeat: ${rssm_action_repeat:${env.domain}}  # PlaNet's per domain: cartpole 8, reacher 4, cup 4, finger 2,
                          # cheetah 4, walker 2 (others 2)
max_episode_steps: ${rssm_dmc_time_limit:${env.action_repeat}}  # agent steps of the suite's 1,000-step episode
terminates: false         # the suite's episodes end only at the time limit
oracle: null
settings_for: null
