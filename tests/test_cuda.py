"""The GPU path (issue 13, item 5): `sac.device=cuda` end to end, for every registered method.

Where torch sees a CUDA device: a smoke run of every method through the command line; every
method through the engine, its replay buffers, networks, optimiser state and method state on
the device; a CUDA run starting from the CPU run's networks; exact resumes from a mid-task
checkpoint, taken from memory (as tests/test_engine.py does on the CPU) and through a checkpoint
file as a worker loads it; Ctrl-C and `lrlbench resume` of a CUDA job; bf16 autocast on CUDA.
Those tests are skipped where there is no CUDA device.

The project never requires a GPU. Asking for one that is not there is refused before anything is
written; `sac.device=cuda` without CUDA is tested in test_hardening.py
(`test_cuda_device_without_cuda_is_one_line`: one line, exit 2, no database),
test_experiment.py (`test_a_cuda_device_this_machine_lacks_is_refused`) and test_sac_agent.py
(`test_asking_for_cuda_without_it_is_a_clear_error`); those are skipped on a GPU machine. The two
tests at the end run everywhere: a device index beyond the machine's (`cuda:N`, N its number of
CUDA devices: `cuda:0` without CUDA).
"""

from __future__ import annotations

import os

# cuBLAS is bitwise reproducible on one stream with a fixed workspace; set before its first use.
os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from conftest import (
    SEQUENCE,
    SEQUENCE_STEPS,
    SUITE,
    assert_same,
    final_matrices,
    interrupted_run,
    lrlbench,
    rows,
)

from lrlbench.envs import FlatEnv
from lrlbench.methods.registry import available, get
from lrlbench.runner import checkpoint
from lrlbench.runner.engine import LifelongRun, MemorySink, Schedule, task_envs
from lrlbench.sac.agent import SACAgent, to_device
from lrlbench.sac.config import SACConfig
from lrlbench.sac.hooks import Method

CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device here")
ON_CUDA = dataclasses.replace(SEQUENCE, device="cuda")
ORDER = ("T0", "T3")
EPISODE = SUITE.timing.episode_steps
EVERY = 2 * EPISODE  # periodic evaluations and mid-task checkpoints, every two episodes
CPU_RESIDENT = frozenset({"_act_cpu", "_staging"})
"""Host-side staging rows, CPU by design: the one observation `act` sends to the device, and the
one transition `ReplayBuffer.add` copies to it."""


def run_on(config: SACConfig, method: Method, checkpoint_state: dict[str, Any] | None = None
           ) -> tuple[LifelongRun, MemorySink]:
    """A two-task run of `method` through the production engine, output kept in memory."""
    agent = SACAgent(FlatEnv.observation_dim, FlatEnv.action_dim, len(ORDER), config, seed=0,
                     method=method)
    schedule = Schedule(steps_per_task=SEQUENCE_STEPS, eval_every=EVERY, n_eval_episodes=1,
                        checkpoint_every=EVERY, episode_steps=EPISODE)
    sink = MemorySink()
    run = LifelongRun(agent, task_envs(ORDER, SUITE, 0), schedule, sink,
                      joint=method.layout == "joint")
    run.run(checkpoint_state)
    return run, sink


def placements(root: object) -> list[tuple[str, torch.device]]:
    """(path, device) of every tensor and generator reachable from `root` through lrlbench
    objects, containers, modules (parameters and buffers) and optimisers (their state)."""
    found: list[tuple[str, torch.device]] = []
    seen: set[int] = set()

    def walk(obj: object, path: str) -> None:
        if id(obj) in seen:
            return
        seen.add(id(obj))
        if isinstance(obj, torch.Tensor | torch.Generator):
            found.append((path, obj.device))
        elif isinstance(obj, torch.nn.Module):
            for name, tensor in [*obj.named_parameters(), *obj.named_buffers()]:
                walk(tensor, f"{path}.{name}")
        elif isinstance(obj, torch.optim.Optimizer):
            for n, state in enumerate(obj.state.values()):
                walk(state, f"{path}.state[{n}]")
        elif isinstance(obj, dict):
            for key, value in obj.items():
                walk(value, f"{path}[{key!r}]")
        elif isinstance(obj, list | tuple):
            for n, value in enumerate(obj):
                walk(value, f"{path}[{n}]")
        elif type(obj).__module__.startswith("lrlbench") and not isinstance(obj, type):
            names = ([f.name for f in dataclasses.fields(obj)] if dataclasses.is_dataclass(obj)
                     else list(vars(obj)))
            for name in names:
                if name not in CPU_RESIDENT:
                    walk(getattr(obj, name), f"{path}.{name}")

    walk(root, type(root).__name__)
    return found


def off_cuda(root: object) -> list[str]:
    """Paths of the tensors and generators reachable from `root` that are not on a GPU."""
    return [path for path, device in placements(root) if device.type != "cuda"]


def finite_metrics(sink: MemorySink) -> bool:
    return all(math.isfinite(v) for r in sink.train_log for v in r.metrics.values()
               if v is not None)


@pytest.fixture(scope="module", params=sorted(available()))
def cuda_run(request: pytest.FixtureRequest) -> tuple[str, LifelongRun, MemorySink]:
    """One uninterrupted two-task run of the method on CUDA, with periodic checkpoints."""
    name = request.param
    return name, *run_on(ON_CUDA, get(name).build())


def mid_task_checkpoint(name: str, sink: MemorySink) -> tuple[int, dict[str, Any]]:
    """The first checkpoint past two episodes of the second task (or, joint, of the phase)."""
    phase = 0 if get(name).cls.layout == "joint" else 1
    return next((n, s) for n, s in ((n, sink.checkpoint(n)) for n in range(len(sink.checkpoints)))
                if s["task_index"] == phase and s["step"] > EVERY)


def assert_continues_exactly(run: LifelongRun, sink: MemorySink, n: int, state: dict[str, Any],
                             resumed: LifelongRun, resumed_sink: MemorySink) -> None:
    after = state["agent"]["env_steps"]
    assert resumed_sink.evaluations == [r for r in sink.evaluations if r.global_step > after]
    assert resumed_sink.train_log == [r for r in sink.train_log if r.global_step > after]
    assert len(resumed_sink.checkpoints) == len(sink.checkpoints) - n - 1
    assert_same(resumed.agent.state_dict(), run.agent.state_dict())
    assert_same(resumed.agent.method.state_dict(), run.agent.method.state_dict())
    assert resumed_sink.drift == sink.drift


# -- where CUDA is: end to end ----------------------------------------------------------------

@CUDA
@pytest.mark.slow
def test_a_smoke_run_of_every_method_on_cuda_stores_finite_results(tmp_path: Path) -> None:
    db = tmp_path / "runs.sqlite"
    result = lrlbench("run", "--algo", "all", "--preset", "smoke", "--workers", "4", "--db",
                      str(db), "--set", "sac.device=cuda", cwd=tmp_path, timeout=1800)
    assert result.returncode == 0, result.stdout + result.stderr
    jobs = rows(db, "select method, state, error from jobs")
    assert {method for method, _, _ in jobs} == set(available())
    assert [j for j in jobs if j[1] != "done"] == []
    matrices = final_matrices(db)
    assert len(matrices) == len(jobs)
    assert all(np.isfinite(p).all() for p in matrices.values())
    assert rows(db, "select distinct device from attempts") == [("cuda",)]


@CUDA
def test_every_method_trains_on_cuda_with_finite_results(cuda_run) -> None:
    name, run, sink = cuda_run
    assert np.isfinite(sink.p_matrix()).all()
    assert finite_metrics(sink)
    trains, joint = get(name).cls.trains, get(name).cls.layout == "joint"
    assert run.agent.env_steps == (len(ORDER) * SEQUENCE_STEPS if trains else 0)
    if trains and not joint:
        assert len(sink.drift) == len(ORDER) - 1


@CUDA
def test_replay_networks_optimisers_and_method_state_live_on_cuda(cuda_run) -> None:
    """Nothing the agent or its method keeps is on the CPU but the two staging rows (so no
    update reads host memory), and each replay buffer is one device tensor."""
    _, run, _ = cuda_run
    agent = run.agent
    assert off_cuda(agent) == []
    assert all(b.data.is_cuda for b in agent.buffers)
    assert agent.generator.device.type == "cuda"


@CUDA
@pytest.mark.parametrize("name", sorted(available()))
def test_a_cuda_agent_starts_from_the_cpu_agents_networks(name: str) -> None:
    """Networks are initialised on the CPU from the seed, then moved: a CUDA run and a CPU run
    of the same seed start from the same weights."""
    on_cpu = SACAgent(FlatEnv.observation_dim, FlatEnv.action_dim, 2, SEQUENCE, seed=3,
                      method=get(name).build())
    on_gpu = SACAgent(FlatEnv.observation_dim, FlatEnv.action_dim, 2, ON_CUDA, seed=3,
                      method=get(name).build())
    cpu = torch.device("cpu")
    assert_same(to_device(dict(on_gpu.actor.state_dict()), cpu), dict(on_cpu.actor.state_dict()))
    for cpu_critic, gpu_critic in zip(on_cpu.critics, on_gpu.critics, strict=True):
        assert_same(to_device(dict(gpu_critic.state_dict()), cpu), dict(cpu_critic.state_dict()))


@CUDA
def test_resume_on_cuda_from_a_mid_task_checkpoint_is_bit_identical(cuda_run) -> None:
    """As tests/test_engine.py on the CPU: restart from the first checkpoint inside task 1 in a
    fresh agent and method; the rest of the run is the same, number for number."""
    name, run, sink = cuda_run
    if not get(name).cls.trains:
        pytest.skip(f"{name} does not train: it takes no mid-task checkpoint")
    n, state = mid_task_checkpoint(name, sink)
    resumed, resumed_sink = run_on(ON_CUDA, get(name).build(), state)
    assert off_cuda(resumed.agent) == []
    assert_continues_exactly(run, sink, n, state, resumed, resumed_sink)


@CUDA
def test_resume_on_cuda_from_a_checkpoint_file_is_bit_identical(cuda_run, tmp_path: Path
                                                                 ) -> None:
    """The same through a checkpoint file, loaded as a worker loads it (`checkpoint.load` maps
    every tensor to the CPU): the restored method state and kept drift states must come back
    to the device."""
    name, run, sink = cuda_run
    if not get(name).cls.trains:
        pytest.skip(f"{name} does not train: it takes no mid-task checkpoint")
    n, state = mid_task_checkpoint(name, sink)
    identity = checkpoint.Identity(database="test", experiment="cuda", job_id=1,
                                   protocol_hash="0" * 64, method=name, order=ORDER, seed=0)
    path = tmp_path / "job1-attempt1.pt"
    checkpoint.save(path, state, identity, attempt=1)
    loaded = checkpoint.load(path, identity, attempt=2)
    resumed, resumed_sink = run_on(ON_CUDA, get(name).build(), loaded)
    assert off_cuda(resumed.agent) == []
    assert_continues_exactly(run, sink, n, state, resumed, resumed_sink)


@CUDA
@pytest.mark.slow
def test_ctrl_c_in_the_second_task_and_resume_of_a_cuda_job_is_exact(tmp_path: Path) -> None:
    """The worker path end to end: interrupted inside task 1 (so the checkpoint carries task 0's
    drift states), resumed by `lrlbench resume`, equal to the uninterrupted run."""
    args = ["--workers", "1", "--steps-per-task", "4000", "--set", "sac.device=cuda:0"]
    reference = tmp_path / "reference.sqlite"
    whole = lrlbench("run", "--algo", "sac", "--preset", "smoke", *args, "--db", str(reference),
                     cwd=tmp_path, timeout=1200)
    assert whole.returncode == 0, whole.stderr
    db = tmp_path / "runs.sqlite"
    code, out = interrupted_run(db, *args, until="task_index = 1 and checkpoint is not null")
    assert code == 130, out
    assert rows(db, "select state, task_index from jobs") == [("pending", 1)]
    resumed = lrlbench("resume", "--db", str(db), "--workers", "1", cwd=tmp_path, timeout=1200)
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert rows(db, "select state, attempt from jobs") == [("done", 2)]
    query = ("select kind, trained_task_index, eval_task_index, global_step, mean_return "
             "from evaluations order by 1, 2, 3, 4")
    assert rows(db, query) == rows(reference, query)
    drift = "select task_index, kl, action_distance, n_states from policy_drift"
    assert rows(db, drift) == rows(reference, drift)
    assert rows(db, "select distinct device from attempts") == [("cuda:0",)]


@CUDA
@pytest.mark.parametrize("name", sorted(available()))
def test_bf16_on_cuda_runs_every_method_with_finite_results(name: str) -> None:
    run, sink = run_on(dataclasses.replace(ON_CUDA, precision="bf16"), get(name).build())
    assert np.isfinite(sink.p_matrix()).all()
    assert finite_metrics(sink)
    agent = run.agent
    obs = torch.zeros(8, agent.obs_dim, device=agent.device)
    with agent.autocast():
        features = agent.actor.features(obs, 0)
        q = agent.critics[0](obs, torch.zeros(8, agent.act_dim, device=agent.device))
    assert features.dtype == torch.bfloat16  # autocast is active on the CUDA device
    assert q.dtype == torch.float32  # the critic's readout stays fp32
    assert off_cuda(agent) == []


# -- everywhere: a device this machine lacks ----------------------------------------------------

def missing_device() -> tuple[str, int]:
    """A CUDA device this machine does not have, and how many it has."""
    count = torch.cuda.device_count() if torch.cuda.is_available() else 0
    return f"cuda:{count}", count


def assert_one_line_error(result, needle: str) -> None:
    assert result.returncode == 2, result.stdout + result.stderr
    assert "Traceback" not in result.stdout + result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], lines


def test_run_refuses_a_cuda_device_this_machine_lacks_in_one_line_writing_nothing(
        tmp_path: Path) -> None:
    device, count = missing_device()
    result = lrlbench("run", "--algo", "sac", "--preset", "smoke", "--workers", "1", "--db",
                      str(tmp_path / "runs.sqlite"), "--set", f"sac.device={device}",
                      cwd=tmp_path)
    assert_one_line_error(result, f"sac.device = '{device}', but this machine has {count} CUDA "
                                  "device(s); use sac.device=cpu")
    assert list(tmp_path.iterdir()) == []  # no database, no checkpoint folder


def test_train_refuses_a_cuda_device_this_machine_lacks_in_one_line_writing_nothing(
        tmp_path: Path) -> None:
    device, _ = missing_device()
    out = tmp_path / "out"
    result = lrlbench("train", "--task", "T0", "--steps", "40", "--eval-every", "40",
                      "--eval-episodes", "1", "--device", device, "--out", str(out),
                      cwd=tmp_path)
    assert_one_line_error(result, device)
    assert list(tmp_path.iterdir()) == []
