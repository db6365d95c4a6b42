"""The lifelong engine every run uses: a two-task run of every registered method, its periodic
evaluations and checkpoints, and an exact resume from a mid-task checkpoint."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from conftest import SEQUENCE, SEQUENCE_STEPS, SUITE, assert_same, run_lifelong

from lrlbench.envs import FlatEnv
from lrlbench.methods.registry import available, get
from lrlbench.runner.drift import DRIFT_STATES, gaussian_kl
from lrlbench.runner.engine import Interrupted, LifelongRun, MemorySink, Schedule, task_envs
from lrlbench.sac.agent import SACAgent

EPISODE = SUITE.timing.episode_steps
EVERY = 2 * EPISODE  # periodic evaluations and mid-task checkpoints, every two episodes


@pytest.fixture(scope="module", params=sorted(available()))
def method_run(request: pytest.FixtureRequest):
    """One uninterrupted two-task run of the method, with periodic evaluations and checkpoints."""
    name = request.param
    return name, run_lifelong(get(name).build(), eval_every=EVERY, checkpoint_every=EVERY)


def test_a_run_stores_initial_periodic_and_final_evaluations(method_run) -> None:
    name, run = method_run
    kinds = [r.kind for r in run.sink.evaluations]
    k = 2
    # Phases: one per task, or (the multi-task baseline) one of all tasks for k times the steps.
    phases, steps = (1, k * SEQUENCE_STEPS) if get(name).cls.layout == "joint" else (
        k, SEQUENCE_STEPS)
    trains = get(name).cls.trains
    assert kinds.count("initial") == k and kinds.count("final") == phases * k
    assert kinds.count("periodic") == ((steps - 1) // EVERY * phases * k if trains else 0)
    assert run.p.shape == (phases, k) and np.isfinite(run.p).all()
    # Checkpoints: every EVERY steps within a phase, and after each phase.
    mid = (steps - 1) // EVERY * phases if trains else 0
    assert len(run.sink.checkpoints) == mid + phases
    assert run.agent.env_steps == (phases * steps if trains else 0)


def test_resume_from_a_mid_task_checkpoint_is_bit_identical(method_run) -> None:
    """Restart from the first checkpoint inside task 1 in a fresh agent and method (loaded as
    a worker loads a checkpoint file): the rest of the run is the same, number for number."""
    name, run = method_run
    if not get(name).cls.trains:
        pytest.skip(f"{name} does not train: it takes no mid-task checkpoint")
    states = [run.sink.checkpoint(n) for n in range(len(run.sink.checkpoints))]
    phase = 0 if get(name).cls.layout == "joint" else 1  # the second task, or mid-joint
    n, state = next((n, s) for n, s in enumerate(states)
                    if s["task_index"] == phase and s["step"] > EVERY)
    resumed = run_lifelong(get(name).build(), eval_every=EVERY, checkpoint_every=EVERY,
                           checkpoint=state)
    later = [r for r in run.sink.evaluations if r.global_step > state["agent"]["env_steps"]]
    assert resumed.sink.evaluations == later
    assert resumed.sink.train_log == [r for r in run.sink.train_log
                                      if r.global_step > state["agent"]["env_steps"]]
    assert len(resumed.sink.checkpoints) == len(states) - n - 1
    assert_same(resumed.agent.state_dict(), run.agent.state_dict())
    assert_same(resumed.agent.method.state_dict(), run.agent.method.state_dict())
    assert resumed.sink.drift == run.sink.drift  # the kept drift states travel in checkpoints


def test_a_stop_checkpoints_at_the_next_episode_end_and_resumes_exactly() -> None:
    """The path Ctrl-C takes: the stop flag is seen at the next episode boundary, a checkpoint
    is written there, and `Interrupted` is raised; resuming from it finishes the run exactly."""
    schedule = Schedule(steps_per_task=SEQUENCE_STEPS, eval_every=0, n_eval_episodes=1,
                        checkpoint_every=0, episode_steps=EPISODE)
    stop = threading.Event()

    class StopAfterThreeEpisodes(MemorySink):
        def on_episode(self, task_index, progress, global_step) -> None:
            if global_step == 3 * EPISODE:
                stop.set()

    agent = SACAgent(FlatEnv.observation_dim, FlatEnv.action_dim, 2, SEQUENCE, seed=0,
                     method=get("ewc").build())
    sink = StopAfterThreeEpisodes()
    with pytest.raises(Interrupted):
        LifelongRun(agent, task_envs(("T0", "T3"), SUITE, 0), schedule, sink, stop).run()
    state = sink.checkpoint()
    assert (state["task_index"], state["step"]) == (0, 3 * EPISODE)
    resumed = run_lifelong(get("ewc").build(), checkpoint=state)
    whole = run_lifelong(get("ewc").build())
    assert sink.evaluations + resumed.sink.evaluations == whole.sink.evaluations
    assert_same(resumed.agent.state_dict(), whole.agent.state_dict())


def test_a_non_finite_loss_stops_the_run_with_its_task_and_step() -> None:
    with pytest.raises(FloatingPointError, match=r"non-finite loss at task 0, step \d+"):
        run_lifelong(get("sac").build(), config=SEQUENCE.__class__(
            **{**SEQUENCE.to_dict(), "actor_lr": 1e30, "critic_lr": 1e30}))


def test_a_stop_mid_episode_takes_effect_within_the_grace_and_resumes_from_the_last_checkpoint(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """An episode that does not end in time does not hold a stop up: the run stops where it is
    (no new checkpoint), and rerunning from the last checkpoint (here: none) is exact."""
    from lrlbench.runner import engine

    monkeypatch.setattr(engine, "STOP_GRACE_S", 0.0)
    schedule = Schedule(steps_per_task=SEQUENCE_STEPS, eval_every=EPISODE // 2,
                        n_eval_episodes=1, checkpoint_every=0, episode_steps=EPISODE)
    stop = threading.Event()

    class StopMidEpisode(MemorySink):
        def write_evaluations(self, rows) -> None:
            super().write_evaluations(rows)
            if rows[0].kind == "periodic" and rows[0].global_step == 5 * EPISODE // 2:
                stop.set()  # half-way through the third episode

    agent = SACAgent(FlatEnv.observation_dim, FlatEnv.action_dim, 2, SEQUENCE, seed=0,
                     method=get("sac").build())
    sink = StopMidEpisode()
    with pytest.raises(Interrupted, match="stopped mid-episode"):
        LifelongRun(agent, task_envs(("T0", "T3"), SUITE, 0), schedule, sink, stop).run()
    assert agent.env_steps < 3 * EPISODE and not sink.checkpoints


def test_the_multitask_baseline_trains_every_task_in_turn_for_its_share_of_steps() -> None:
    run = run_lifelong(get("multitask").build(), order=("T0", "T3", "T6"))
    assert [len(b) for b in run.agent.buffers] == [SEQUENCE_STEPS] * 3  # an equal share each
    episodes = [r.task_index for r in run.sink.train_log]
    assert episodes == [0, 1, 2] * (len(episodes) // 3)  # whole episodes, taken in turn
    finals = [(r.trained_task_index, r.eval_task_index) for r in run.sink.evaluations
              if r.kind == "final"]
    assert finals == [(0, 0), (0, 1), (0, 2)]  # one row: the p matrix of a joint job


def test_policy_drift_is_measured_on_each_past_tasks_kept_states() -> None:
    """Oracle never touches a past task's trunk or head: zero drift, exactly; fine-tuned SAC's
    task-0 policy moves. One row per past task, none for the last."""
    oracle = run_lifelong(get("oracle").build(), order=("T0", "T3", "T6"))
    assert [(d.task_index, d.task_id, d.kl, d.action_distance) for d in oracle.sink.drift] == [
        (0, "T0", 0.0, 0.0), (1, "T3", 0.0, 0.0)]
    sac = run_lifelong(get("sac").build())
    (row,) = sac.sink.drift
    assert row.kl > 0 and row.action_distance > 0
    assert row.n_states == min(DRIFT_STATES, SEQUENCE_STEPS)  # every row of a small buffer
    assert not run_lifelong(get("multitask").build()).sink.drift  # one phase: nothing to drift


def test_the_gaussian_kl_is_the_kl_of_the_distributions() -> None:
    import torch
    from torch.distributions import Independent, Normal, kl_divergence

    g = torch.Generator().manual_seed(0)
    mean_p, mean_q = torch.randn(5, 9, generator=g), torch.randn(5, 9, generator=g)
    log_p, log_q = torch.randn(5, 9, generator=g) * 0.3, torch.randn(5, 9, generator=g) * 0.3
    expected = kl_divergence(Independent(Normal(mean_p, log_p.exp()), 1),
                             Independent(Normal(mean_q, log_q.exp()), 1))
    torch.testing.assert_close(gaussian_kl(mean_p, log_p, mean_q, log_q), expected)
