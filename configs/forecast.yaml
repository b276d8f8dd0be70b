# Monte-Carlo forecast of a saved model on one saved episode, and the coverage of its intervals on all of them:
#   python scripts/forecast.py checkpoint=outputs/<run> start=50 horizon=30
defaults:
  - forecast_schema      # typed settings (rssm_mpc/jobs/schema.py)
  - _self_

checkpoint: ???           # a run's checkpoint.pt, or the run directory holding it
data: auto                # auto: the held-out episodes saved beside it (<run>/data/heldout); or a dataset folder
episode: 0                # which episode of the data to forecast
start: 50                 # forecast from this step: observations 0..start are the history
horizon: 30               # steps forecast, under the episode's real actions
samples: 32               # latent draws per member (rollouts: members x samples)
latent_draws: both        # which latents the draws sample (the others take their mode): both | posterior | prior
                          # (the last two for studies of the spread: their forecasts err several times more)
coverage: true            # also measure how often the 50% and 90% intervals hold the truth, on every episode
calibrate: true           # with coverage: fit calibrated intervals on the even-numbered episodes, check them on the rest
calibration: null         # or a forecast run's forecast.json: use its fitted intervals (coverage on every episode)
coverage_horizon: 15      # steps ahead measured
warmup: 5                 # coverage: real steps filtered before the first start point
stride: 5                 # coverage: steps between start points
fit_stride: 1             # calibrate: steps between the start points fitted on (more give the expected error
                          # more analogs: similar start points whose errors it reads)
seed: 0
device: auto
threads: null

hydra:
  # Nothing in the run directory before the job has checked it is its own: the job writes .hydra/ itself
  # (rssm_mpc.jobs.hydra_job: HydraJob.write_record).
  output_subdir: null
  run:
    dir: outputs/forecast/${now:%Y-%m-%d}/${now:%H-%M-%S}
  job:
    chdir: false
