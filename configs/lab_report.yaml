# The lab report of a finished (or partly finished) planner sweep, written again elsewhere:
#   python scripts/lab_report.py sweep_dir=multirun/sweep_planner/<date>/<time>
# Reads the cells' cell.json files; writes lab.csv, lab.json and lab.png into the run directory.
sweep_dir: ???            # a scripts/sweep_planner.py sweep directory

hydra:
  # Nothing in the run directory before the job has checked it is its own: the job writes .hydra/ itself
  # (rssm_mpc.jobs.hydra_job: HydraJob.write_record).
  output_subdir: null
  run:
    dir: outputs/lab_report/${now:%Y-%m-%d}/${now:%H-%M-%S}
  job:
    chdir: false
