"""Reports from the results database: Table 1 and Figs. 2–4 of Yang et al. (CoRL 2021).

This package owns turning stored results into what a reader sees, and reads them only through
`lrlbench.db.results` (which owns the rules: which experiment, which row wins, which code made
a job). `frames` holds one experiment's selection (jobs as a DataFrame, the end-of-task arrays,
the report's conventions of complete and unfinished jobs, and the notes on excluded jobs and
mixed provenance), `tables` computes and renders Table 1 and the per-task forgetting, `render`
the other tables; `figures` draws Figs. 2–4 and the p[i, j] matrices, `drift` policy drift
against forgetting, `learning` the reference runs' table and curves, `calibrate` the protocol
they support, `transfer` Continual World's FT, `comparisons` rliable's comparisons and
performance profiles, `claims` the paper's claims tested, `compare` Table 1 beside the paper's
or another database's, `export` CSV, TensorBoard and MLflow. The metric definitions are
`lrlbench.metrics`. Nothing is imported here, so `import lrlbench.report.frames` does not pay
for matplotlib.
"""
