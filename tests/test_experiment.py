"""The protocol: what decides a job's numbers, how it is stored, and how it is checked on the
way in (`run`) and on the way back (`resume`)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from conftest import SUITE

from lrlbench.envs import FlatEnv
from lrlbench.runner.engine import LifelongRun, MemorySink, task_envs
from lrlbench.runner.experiment import (
    ExperimentError,
    Protocol,
    build_protocol,
    load_presets,
    parse_sets,
    settings_of,
)
from lrlbench.sac.agent import SACAgent

ROOT = Path(__file__).parent.parent
# The smoke protocol's hash: kept through the engine refactor (steps_per_task moved from
# SACConfig to Protocol, bc4e9b5), so experiments made before it resume without --force; it
# changed on purpose only with the suite (T0, T5, T7 enlarged, 02fe8e2).
SMOKE_HASH = "20ecaf097aa434bf52b455e4c74ec8bd3abb67ea07ede17a13a2f9c4fdcecdc7"


def smoke(sets: dict | None = None, steps: int | None = None) -> Protocol:
    return build_protocol(SUITE, load_presets()["smoke"], sets or {}, steps)


def test_the_protocol_owns_the_steps_and_hands_the_engine_its_schedule() -> None:
    protocol = smoke(steps=400)
    schedule = protocol.schedule()
    assert protocol.steps_per_task == schedule.steps_per_task == 400
    assert (schedule.eval_every, schedule.checkpoint_every, schedule.n_eval_episodes) == (
        protocol.eval_every, protocol.checkpoint_every, protocol.n_eval_episodes)
    assert schedule.episode_steps == SUITE.timing.episode_steps
    assert not hasattr(protocol.sac, "steps_per_task")


def test_the_stored_protocol_round_trips_and_keeps_its_hash() -> None:
    protocol = smoke({"ewc": {"reg_coef": 5.0}})
    again = Protocol.from_dict(protocol.to_dict(), SUITE)
    assert again == protocol and again.config_hash() == protocol.config_hash()
    assert smoke().config_hash() == SMOKE_HASH


def test_a_stored_protocol_with_an_option_this_version_rejects_is_refused_on_resume() -> None:
    stored = smoke().to_dict()
    stored["method_options"] = {"ewc": {"lam": 1e4}}
    with pytest.raises(ExperimentError, match=r"ewc.*no option 'lam'; valid: .*reg_coef"):
        Protocol.from_dict(stored, SUITE)
    stored = smoke().to_dict()
    stored["sac"]["batch_size"] = 0
    with pytest.raises(ExperimentError, match=r"batch_size = 0 is invalid"):
        Protocol.from_dict(stored, SUITE)


def test_every_set_example_the_documentation_gives_is_a_valid_option() -> None:
    """README, docs and the error hint for a malformed --set suggest options that exist."""
    texts = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    examples = {m for path in texts
                for m in re.findall(r"--set ([a-z0-9_]+\.[a-z_]+=[^\s`'\"]+)", path.read_text())}
    with pytest.raises(ExperimentError) as hint:
        parse_sets(["oops"])
    suggested = set(re.findall(r"([a-z0-9_]+\.[a-z_]+=\S+?)(?= or |$)", str(hint.value)))
    assert len(suggested) == 2 and len(examples) >= 2, (suggested, examples)
    examples |= suggested
    from lrlbench.methods.registry import available

    for example in sorted(examples):
        section = example.partition(".")[0]
        if section not in {"sac", *available()}:
            continue  # runner keys have their own tests; docs may sketch a method of your own
        smoke(parse_sets([example]))


@pytest.mark.parametrize("key", ["steps_per_task", "eval_every", "n_eval_episodes",
                                 "checkpoint_every"])
@pytest.mark.parametrize("value", [0, -40, True, 1.5])
def test_runner_values_are_positive_integers(key: str, value: object) -> None:
    with pytest.raises(ExperimentError, match=f"{key} must be a positive integer"):
        smoke({"runner": {key: value}})


def test_orders_that_coincide_on_the_chosen_tasks_run_once() -> None:
    from lrlbench.runner.experiment import resolve_orders

    two = resolve_orders(SUITE, ["T0", "T3"], 3, None)
    assert two == {"forward": ("T0", "T3"), "reverse": ("T3", "T0")}  # shuffled = forward here
    assert len(resolve_orders(SUITE, list(SUITE.tasks), 3, None)) == 3


def test_jobs_that_cannot_fit_this_machine_are_refused_before_they_start() -> None:
    from lrlbench.runner.experiment import check_resources

    paper_like = smoke({"sac": {"buffer_capacity": 100_000}}, steps=80_000)
    check_resources(paper_like, n_tasks=10, workers=1)  # ~1 GB: fits
    huge = smoke({"sac": {"buffer_capacity": 1_000_000_000}})
    with pytest.raises(ExperimentError, match=r"buffer_capacity = 1000000000 makes one task's "
                                              r"replay buffer 197\.4 GiB"):
        check_resources(huge, n_tasks=2, workers=1)
    with pytest.raises(ExperimentError, match=r"1000 worker\(s\) would need about .* fewer "
                                              r"--workers"):
        check_resources(paper_like, n_tasks=10, workers=1000)
    # the estimate sizes the buffers the agent really allocates: one row per transition
    from lrlbench.runner.experiment import PROCESS_BYTES, job_memory_bytes
    from lrlbench.sac.replay import ReplayBuffer

    row = ReplayBuffer(FlatEnv.observation_dim, FlatEnv.action_dim, 1).data.nbytes
    assert job_memory_bytes(paper_like, 10) == PROCESS_BYTES + 10 * 80_000 * row


def test_a_cuda_device_this_machine_lacks_is_refused() -> None:
    import torch

    from lrlbench.runner.experiment import check_resources

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    with pytest.raises(ExperimentError, match=r"sac.device = 'cuda', but this machine has 0 "
                                              r"CUDA device\(s\)"):
        check_resources(smoke({"sac": {"device": "cuda"}}), n_tasks=2, workers=1)


@pytest.mark.parametrize(("key", "value", "message"), [
    ("actor_lr", "inf", r"actor_lr = inf is invalid; it must be a finite positive number"),
    ("alpha", "nan", r"alpha = nan is invalid"),
    ("batch_size", "true", r"batch_size = True is invalid; it must be a positive int"),
])
def test_non_finite_or_mistyped_sac_values_are_one_line_errors(key, value, message) -> None:
    with pytest.raises(ExperimentError, match=message):
        smoke(parse_sets([f"sac.{key}={value}"]))


def test_each_method_layout_gets_its_own_jobs() -> None:
    from lrlbench.runner.experiment import Grid

    orders = {"forward": ("T0", "T3"), "reverse": ("T3", "T0")}
    jobs = Grid(["sac", "multitask", "reference"], orders, [0, 1]).jobs()
    by_method: dict[str, list] = {}
    for job in jobs:
        by_method.setdefault(job.method, []).append((job.order_id, job.order, job.seed))
    assert len(by_method["sac"]) == 4  # every (order, seed)
    assert by_method["multitask"] == [("forward", ("T0", "T3"), 0), ("forward", ("T0", "T3"), 1)]
    assert by_method["reference"] == [("T0", ("T0",), 0), ("T0", ("T0",), 1),
                                      ("T3", ("T3",), 0), ("T3", ("T3",), 1)]


def test_a_presets_method_sections_are_method_options_and_set_overrides_them() -> None:
    presets = load_presets()
    protocol = build_protocol(SUITE, presets["paper-code"], {}, None)
    assert protocol.method_options["gem"]["memory_strength"] == 0.0
    assert protocol.n_eval_episodes == 1 and protocol.sac.learning_starts == 257
    overridden = build_protocol(SUITE, presets["paper-code"],
                                parse_sets(["gem.memory_strength=0.5"]), None)
    assert overridden.method_options["gem"]["memory_strength"] == 0.5
    assert overridden.method_options["gem"]["trunk_only"] is True


def test_final_evaluations_may_use_more_episodes_than_the_periodic_ones() -> None:
    """`runner.n_final_episodes`: the p[i, j] (initial and end-of-task evaluations) from more
    episodes than the periodic curve; stored only when set, so older protocols keep their hash."""
    smoke = load_presets()["smoke"]
    base = build_protocol(SUITE, smoke, {}, None)
    more = build_protocol(SUITE, smoke, {"runner": {"n_final_episodes": 4}}, None)
    assert "n_final_episodes" not in base.to_dict() and more.to_dict()["n_final_episodes"] == 4
    assert more.config_hash() != base.config_hash()
    assert Protocol.from_dict(more.to_dict(), SUITE).schedule() == more.schedule()
    agent = SACAgent(FlatEnv.observation_dim, FlatEnv.action_dim, 1, more.sac, seed=0,
                     method=more.build_method("sac"))
    sink = MemorySink()
    LifelongRun(agent, task_envs(("T0",), SUITE, 0), more.schedule(), sink).run()
    episodes = {(row.kind, row.global_step): row.n_episodes for row in sink.evaluations}
    assert episodes == {("initial", 0): 4, ("periodic", 80): 1, ("final", 160): 4}
    with pytest.raises(ExperimentError, match="n_final_episodes must be a positive integer, "
                       "got 0"):
        build_protocol(SUITE, smoke, {"runner": {"n_final_episodes": 0}}, None)


def test_settings_from_another_preset_make_the_published_authors_experiment() -> None:
    """`--preset quick --settings-from paper-code` is the protocol `results/quick-authors.sqlite`
    was created with by spelling paper-code's tables out as `--set` flags (results/README.md):
    quick's tasks, steps and 41 final episodes, the authors' SAC and method settings."""
    import sqlite3
    from contextlib import closing

    presets = load_presets()
    chosen = settings_of(presets["quick"], presets["paper-code"])
    protocol = build_protocol(SUITE, chosen, {"runner": {"lease_seconds": 120.0}}, None)
    db = ROOT / "results" / "quick-authors.sqlite"
    with closing(sqlite3.connect(f"file:{db}?mode=ro", uri=True)) as con:
        (stored,), = con.execute("select config_hash from experiments "
                                 "where name = 'quick-authors'").fetchall()
    assert protocol.config_hash() == stored
    assert (protocol.steps_per_task, protocol.n_eval_episodes) == (65_000, 5)
    assert protocol.method_options["ewc"] == {"penalty": "authors", "reg_coef": 0.01}
    smoke = settings_of(presets["smoke"], presets["paper-code"])["sac"]
    assert smoke["batch_size"] == 32 and smoke["learning_starts"] == 257  # key by key
