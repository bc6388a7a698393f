"""The evaluation harness: the experiment in the loop, its numbers, files and ablations.

run_data.py     ExperimentConfig, RunData, METHODS (data only, shared by the rest)
loop.py         simulate_and_estimate: simulator -> front-end -> GatedBackEnd, baselines
recorded.py     estimate_log: the same loop on a recorded log (CARMEN or a log folder)
evaluation.py   compute_metrics: ATE/RPE per method, loop counts, χ², timings
metrics.py      ATE and RPE with evo's definitions, in SE(2)
baselines.py    odometry, GTSAM LM, iSAM2 and LAGO on the same graph
run_folder.py   write_run: the run folder, whole or not at all
report.py       report.md;  plots.py: the PNG figures
experiment.py   run_experiment: the loop, then the run folder
ablation/       grids of experiments: grid, cells, executors, sweep, results
"""
