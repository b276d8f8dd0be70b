# @package _global_
# No preset: the settings of config.yaml and the chosen groups stand.
