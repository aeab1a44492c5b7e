"""The declared protocols hold for what the package ships: every registered source is a
`Source`, every policy the evaluator makes is an `EvalPolicy`, a perturbation is what an env
asks of one, and every env class offers what `SimEnv` declares."""
from __future__ import annotations

import inspect
import typing

import pytest

from wp_data.core.errors import UserError


def declared(protocol) -> list[str]:
    """The methods (and properties) a Protocol declares."""
    return [n for n, v in vars(protocol).items() if not n.startswith("_") and (callable(v) or isinstance(v, property))]


def test_every_registered_source_module_is_a_source():
    from wp_data.sources import SOURCE_MODULES, Source, load_source
    want = {n: len(inspect.signature(getattr(Source, n)).parameters) - 1 for n in declared(Source)}
    assert set(want) == {"detect", "list_episodes", "read_episode"}
    for name in set(SOURCE_MODULES.values()):
        module = load_source(name)
        for fn, n in want.items():
            params = inspect.signature(getattr(module, fn)).parameters
            assert len(params) >= n, f"{name}.{fn} takes {list(params)}, the Source protocol passes {n}"


def test_a_source_module_without_the_functions_is_refused_by_name():
    from wp_data.sources import load_source
    with pytest.raises(UserError, match=r"source module wp_data.core.errors lacks detect, list_episodes, read_episode"):
        load_source("wp_data.core.errors")


def test_every_policy_the_evaluator_makes_is_an_eval_policy():
    from wp_data.policies import adapters
    from wp_data.policies.adapters import EvalPolicy, make_policy
    for spec in ("zero", "random", "expert"):
        assert isinstance(make_policy(spec), EvalPolicy), spec
    # the ones that need a run, a server or a checkpoint: the class offers every method
    from wp_data.policies.lerobot import LeRobotPolicy
    methods = [n for n in declared(EvalPolicy)]
    for cls in (adapters.CheckpointPolicy, adapters.WebsocketPolicy, adapters.OpenpiPolicy, LeRobotPolicy):
        assert all(callable(getattr(cls, m, None)) for m in methods), (cls, methods)


def test_a_perturbation_is_what_an_env_asks_of_one():
    from wp_data.sim.envs import EnvPerturbation
    from wp_data.sim.envs.perturb import Perturbation
    p = Perturbation("camera", 2, seed=1)
    assert all(callable(getattr(p, m)) for m in declared(EnvPerturbation)) and p.active
    hints = typing.get_type_hints(EnvPerturbation)
    assert set(hints) == {"active"}


def test_every_env_class_offers_what_sim_env_declares():
    from wp_data.sim.envs import SimEnv
    from wp_data.sim.envs.libero_env import LiberoTask
    from wp_data.sim.envs.libero_plus_env import LiberoPlusTask
    from wp_data.sim.envs.tasks import SimTask
    for cls in (SimTask, LiberoTask, LiberoPlusTask):
        missing = [m for m in declared(SimEnv) if not hasattr(cls, m)]
        assert missing == [], (cls.__name__, missing)
        assert cls.embodiment.action_dim == len(cls.robot_spec.sim.action_names)
