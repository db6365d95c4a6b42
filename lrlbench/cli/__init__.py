"""The `lrlbench` command line: one module per command group (`tasks`, `train`, `run` with `resume`
and `status`, `report`, `export`, `render-episode`, `db`), each turning options into calls on
the packages below it and every problem a user can fix into one line and exit code 2
(`common.UserError`). Heavy imports (torch, MuJoCo) happen inside the commands, so `--help` is
instant."""
