"""Running experiments: the lifelong engine and the jobs that drive it.

`engine` owns a lifelong run (train the tasks of an order one after another, evaluate every
task after each and periodically, checkpoint, resume) and writes to a sink; `loop` is one task's
act-step-store-update loop and the evaluation of a policy. `experiment` owns the protocol (what
decides a job's numbers: suite, SAC config, method options, steps, evaluation) and the grid of
jobs. `worker` claims jobs from the results database and runs each through the engine with a
database sink; `executor` (a local process pool) and `ray_executor` (one Ray task per job)
start workers; `checkpoint` writes and reads checkpoint files safely; `drift` measures how far
a past task's policy moved (on states kept when it ended); `drain` ends a session at a job
boundary (`--no-new-jobs-after`, SIGUSR1); `display` shows progress.
"""
