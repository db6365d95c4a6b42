"""The method plugin interface: registry, hook order, and the three baselines."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from conftest import run_lifelong

from lrlbench.methods.registry import UnknownMethodError, available, get
from lrlbench.runner.experiment import check_method_options, parse_sets
from lrlbench.sac.config import SACConfig
from lrlbench.sac.hooks import Method

TINY_STEPS = 120
TINY = SACConfig(random_steps=60, learning_starts=40, batch_size=16,
                 buffer_capacity=500, actor_hidden=(32, 32), trunk_out=40,
                 critic_hidden=(32, 32))
ORDER = ("T0", "T3")


def test_the_papers_ten_methods_are_registered():
    assert set(available()) >= {"oracle", "random", "sac", "l2", "ewc", "agem", "gem", "er",
                                "clos", "apd"}
    assert get("sac").category == "baseline"


def test_unknown_method_and_option_name_what_is_valid():
    with pytest.raises(UnknownMethodError, match=r"unknown method 'ewk'; valid: .*ewc"):
        get("ewk")
    with pytest.raises(UnknownMethodError, match="method 'sac' has no option 'lam'; valid: none"):
        get("sac").build({"lam": 1.0})


class Recorder(Method):
    """Overrides every hook and records the calls (not registered)."""

    def __init__(self) -> None:
        super().__init__(None)
        self.calls: list[tuple[str, int]] = []

    def build_actor(self, spec):
        self.calls.append(("build_actor", -1))
        return None

    def before_task(self, ctx):
        self.calls.append(("before_task", ctx.task))

    def actor_batch(self, batch, ctx):
        self.calls.append(("actor_batch", ctx.task))
        return batch

    def loss_terms(self, actor, batch, ctx):
        self.calls.append(("loss_terms", ctx.task))
        return {"zero": actor.heads[ctx.task].bias.sum() * 0.0}

    def transform_grads(self, params, ctx):
        self.calls.append(("transform_grads", ctx.task))

    def after_update(self, ctx):
        self.calls.append(("after_update", ctx.task))

    def after_task(self, ctx):
        self.calls.append(("after_task", ctx.task))


def test_every_hook_fires_in_the_documented_order():
    recorder = Recorder()
    run_lifelong(recorder, order=ORDER, suite=_suite(), config=TINY, steps=TINY_STEPS)
    # Collapse each update's four hooks into one token and each run of updates into one.
    names = [n for n, _ in recorder.calls]
    per_update = ["actor_batch", "loss_terms", "transform_grads", "after_update"]
    updates = TINY_STEPS - TINY.learning_starts + 1
    expected = ["build_actor"]
    for _task in range(2):
        expected += ["before_task", *per_update * updates, "after_task"]
    assert names == expected
    tasks = [t for n, t in recorder.calls if n != "build_actor"]
    assert tasks == [0] * (len(tasks) // 2) + [1] * (len(tasks) // 2)


def _suite():
    from lrlbench.envs import load_suite

    return load_suite()


def test_random_is_only_evaluated_and_scores_like_random():
    method = get("random").build()
    result = run_lifelong(method, order=ORDER, suite=_suite(), config=TINY, steps=TINY_STEPS,
                          n_eval_episodes=2)
    assert np.all(result.p < -300)  # uniform random actions do not turn the valve


def test_oracle_keeps_past_tasks_exactly_and_sac_does_not():
    """Oracle's task-0 policy is untouched by training task 1; fine-tuned SAC's is not."""
    suite = _suite()
    oracle = run_lifelong(get("oracle").build(), order=ORDER, suite=suite, config=TINY,
                          steps=TINY_STEPS)
    assert oracle.p[1, 0] == oracle.p[0, 0]
    sac = run_lifelong(get("sac").build(), order=ORDER, suite=suite, config=TINY,
                       steps=TINY_STEPS)
    assert sac.p[1, 0] != sac.p[0, 0]


def test_oracle_trunks_are_independent():
    from lrlbench.methods.oracle import SeparateTrunksActor
    from lrlbench.sac.networks import ActorSpec

    actor = SeparateTrunksActor(ActorSpec.from_config(21, 9, 3, TINY))
    obs = torch.randn(4, 21)
    actor.sample(obs, 1, torch.Generator().manual_seed(0))[1].sum().backward()
    grads = [[p.grad is not None for p in t.parameters()] for t in actor.trunks]
    assert grads == [[False] * 3, [True] * 3, [False] * 3]
    assert not torch.equal(actor.features(obs, 0), actor.features(obs, 1))


def test_registry_needs_no_edit_for_a_new_method(tmp_path, monkeypatch):
    """An eleventh method is one file in lrlbench/methods: discovery finds it by itself."""
    import lrlbench.methods as package

    extra = tmp_path / "methods_extra"
    extra.mkdir()
    (extra / "mine.py").write_text(
        "from dataclasses import dataclass\n"
        "from lrlbench.methods.common import NON_NEGATIVE, check_options\n"
        "from lrlbench.methods.registry import register\n"
        "from lrlbench.sac.hooks import Method\n"
        "@dataclass(frozen=True)\nclass MineConfig:\n    strength: float = 1.0\n"
        "    def __post_init__(self):\n        check_options(self, strength=NON_NEGATIVE)\n"
        "@register('mine', config=MineConfig, category='regularisation')\n"
        "class Mine(Method):\n    '''My method.'''\n")
    from lrlbench.methods import registry

    # A copy for this test only: the registry later tests see holds no "mine".
    monkeypatch.setattr(registry, "_REGISTRY", dict(registry._REGISTRY))
    monkeypatch.setattr(package, "__path__", [*package.__path__, str(extra)])
    info = get("mine")
    assert info.category == "regularisation"
    assert info.build({"strength": 2.0}).config.strength == 2.0
    with pytest.raises(ValueError, match=r"MineConfig\.strength = -1 is invalid"):
        info.build({"strength": -1})


def _number_options() -> list[tuple[str, str]]:
    """(method, option) for every option of a registered method that takes an int or float."""
    return [(name, f.name) for name, info in available().items()
            for f in dataclasses.fields(info.config_cls)
            if "bool" not in str(f.type) and ("int" in str(f.type) or "float" in str(f.type))]


@pytest.mark.parametrize(("name", "option"), _number_options())
def test_a_bool_is_never_taken_for_a_number(name, option):
    """`--set ewc.reg_coef=true` parses (as TOML) to True, which must not pass as 1."""
    sets = parse_sets([f"{name}.{option}=true"])
    assert sets == {name: {option: True}}
    field = rf"{get(name).config_cls.__name__}\.{option}"
    with pytest.raises(ValueError, match=rf"^{field} = True is invalid; it must be "):
        get(name).build(sets[name])
    with pytest.raises(ValueError, match=rf"--set {name}: {field} = True is invalid"):
        check_method_options(sets)
