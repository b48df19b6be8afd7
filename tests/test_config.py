"""The configuration's tree: its groups on the command line, each group's checks, and both stored forms."""

import dataclasses
import json
import math
import os

import pytest

from league.store import LeagueStore, run_config_value
from selfplay.config import (
    GROUP_OF,
    AlgoConfig,
    ClusterConfig,
    DenseConfig,
    RecipeConfig,
    RunConfig,
    TrainConfig,
    parse_args,
    resumable_fields,
    resume_schedule_changes,
    stored_fields,
)
from selfplay.presets import SETTINGS, preset

OLD_RUN = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data", "main-f805fa7", "run", "run.json")


def flat_as_stored_before(config: TrainConfig, opponents: str, opponents_late: str = "") -> dict:
    """``config`` as a run.json written before the groups: every field at the top level, its mixtures as the
    text they were asked with."""
    return dict(config.flat(), opponents=opponents, opponents_late=opponents_late)


# --- stored forms ----------------------------------------------------------------------------------
@pytest.mark.parametrize("settings", sorted(SETTINGS))
def test_a_flat_run_json_from_before_loads_into_the_tree_equal_to_the_nested_one(settings):
    texts = ("still=0.7,latest=0.1,history=0.1,random=0.1", "history=0.6,latest=0.4")
    config = preset("pc", settings).replace(seed=4, opponents=texts[0], opponents_late=texts[1], opponents_late_steps=9)
    flat = json.loads(json.dumps(flat_as_stored_before(config, *texts)))
    nested = json.loads(json.dumps(config.to_dict(), sort_keys=True))  # as the store writes it
    assert set(nested) == {"algo", "recipe", "run", "cluster"} and "dense" in nested["recipe"]
    assert TrainConfig.from_dict(flat) == TrainConfig.from_dict(nested) == config
    assert list(TrainConfig.from_dict(nested).recipe.opponents) == ["still", "latest", "history", "random"]
    assert stored_fields(flat) == stored_fields(nested) == config.flat()


def test_the_run_json_checked_in_from_before_loads_and_its_fields_are_found_in_either_form():
    stored = json.load(open(OLD_RUN))
    assert "seed" in stored and "run" not in stored  # flat
    config = TrainConfig.from_dict(stored)
    assert (config.run.run_id, config.algo.num_policies, config.recipe.fall_z_offset) == ("old-run", 3, -0.5)
    assert config.recipe.opponents == {"latest": 0.5, "history": 0.3, "still": 0.1, "random": 0.1}
    for form in (stored, config.to_dict()):
        assert run_config_value(form, "algo") == "pc"
        assert run_config_value(form, "fall_z_offset") == -0.5
        assert run_config_value(form, "approach_coef") == config.recipe.dense.approach_coef
        assert run_config_value(form, "nothing", 7) == 7


def test_an_unknown_key_is_refused_in_either_form():
    for values in ({"bogus": 1}, {"recipe": {"bogus": 1}}):
        with pytest.raises(ValueError, match="bogus"):
            TrainConfig.from_dict(values)


def test_a_resumed_run_compares_its_configuration_with_a_stored_one_of_either_form(tmp_path):
    store = LeagueStore(str(tmp_path))
    for form in ("flat", "nested"):
        run = f"run-{form}"
        config = preset("pc", "selfplay").replace(
            league=str(tmp_path), run_id=run, opponents_late="history=1", opponents_late_steps=1000
        )
        stored = (
            flat_as_stored_before(config, "latest=0.5,history=0.5", "history=1") if form == "flat" else config.to_dict()
        )
        store.write_run_config(run, stored)
        asked = config.replace(resume=True, total_steps=2 * config.run.total_steps)

        def may_change(stored):
            return resumable_fields() + resume_schedule_changes(stored, asked)[0]

        lease, saved_state = store.open_run(
            run, asked.flat(), resume=True, may_change=may_change, stored_fields=stored_fields
        )
        lease.release()
        assert not saved_state
        with pytest.raises(ValueError, match=r"--resume: .*opponents_late: stored \[\['history', 1.0\]\]"):
            store.open_run(
                run,
                asked.replace(opponents_late="latest=1").flat(),
                resume=True,
                may_change=may_change,
                stored_fields=stored_fields,
            )
        lease, _ = store.open_run(  # the mixture itself may change: the next games draw from the new one
            run,
            asked.replace(opponents="latest=1").flat(),
            resume=True,
            may_change=may_change,
            stored_fields=stored_fields,
        )
        lease.release()
    assert {"total_steps", "league", "resume", "device", "num_workers", "opponents"} <= set(resumable_fields())
    assert "lr" not in resumable_fields() and "opponents_late" not in resumable_fields()


def test_a_field_changed_by_name_lands_in_its_group_and_the_default_run_id_follows():
    config = TrainConfig().replace(lr=3e-4, beta=2.0, approach_coef=5.0, num_workers=1, seed=7)
    assert (config.recipe.lr, config.algo.beta, config.recipe.dense.approach_coef) == (3e-4, 2.0, 5.0)
    assert (config.cluster.num_workers, config.run.seed, config.run.run_id) == (1, 7, "pc-seed7")
    assert config.replace(run_id="mine").replace(seed=8).run.run_id == "mine"
    assert TrainConfig().replace(opponents="latest=3,still=1").recipe.opponents == {"latest": 0.75, "still": 0.25}
    with pytest.raises(ValueError, match="--opponents must be KIND=WEIGHT"):
        TrainConfig().replace(opponents="champion=1")
    with pytest.raises(ValueError, match="unknown configuration keys"):
        TrainConfig().replace(recipe=RecipeConfig())


def test_every_field_has_one_name_in_the_tree_and_the_dense_weights_read_theirs():
    from selfplay.shaping import DenseWeights

    groups = (AlgoConfig, RecipeConfig, DenseConfig, RunConfig, ClusterConfig)
    names = [f.name for group in groups for f in dataclasses.fields(group) if f.name != "dense"]
    assert sorted(GROUP_OF) == sorted(names) and len(set(names)) == len(names)  # each name once in the tree
    assert GROUP_OF["lr"] == ("recipe",) and GROUP_OF["approach_coef"] == ("recipe", "dense")
    assert GROUP_OF["algo"] == ("algo",) and GROUP_OF["seed"] == ("run",) and GROUP_OF["backend"] == ("cluster",)
    assert set(DenseWeights.weight_fields()) <= {f.name for f in dataclasses.fields(DenseConfig)}
    dense = DenseConfig(approach_coef=3.0, zero_sum_shaping=True)
    assert DenseWeights.from_config(dense) == DenseWeights(approach=3.0, zero_sum=True)


# --- the command line ------------------------------------------------------------------------------
def test_help_shows_one_panel_per_group_with_todays_flags(capsys):
    with pytest.raises(SystemExit) as exit_info:
        parse_args(["--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    for panel in ("algo options", "recipe options", "recipe.dense options", "run options", "cluster options"):
        assert panel in text, panel
    for name in ("--beta", "--lr", "--opponents", "--approach-coef", "--seed", "--num-workers", "--settings"):
        assert name in text, name
    assert "--recipe." not in text and "--algo.beta" not in text


def test_todays_flags_set_the_fields_of_their_groups():
    config, command = parse_args(
        ["--local", "--settings", "selfplay", "--algo", "clip", "--opponents", "latest=0.5,history=0.5", "--lr", "3e-4"]
    )
    assert command.settings == "selfplay" and config.algo.algo == "clip" and config.algo.num_policies == 1
    assert config.recipe.opponents == {"latest": 0.5, "history": 0.5} and config.recipe.lr == 3e-4
    assert config.run.run_id == "clip-seed0" and config.recipe.dense.zero_sum_shaping
    assert parse_args(["--local", "--algo", "adaptive_kl", "--seed", "3"])[0].run.run_id == "adaptive_kl-seed3"
    assert parse_args(["--local", "--seed", "3", "--run-id", "mine"])[0].run.run_id == "mine"


# --- each group's checks ---------------------------------------------------------------------------
@pytest.mark.parametrize(
    "group, flag",
    [
        (AlgoConfig(num_policies=0), "--num-policies"),
        (AlgoConfig(algo="clip", num_policies=8), "--num-policies"),
        (AlgoConfig(algo="ppo"), "--algo"),
        (AlgoConfig(omega=0.5), "--omega"),
        (AlgoConfig(beta=math.nan), "--beta"),
        (DenseConfig(approach_coef=math.inf), "--approach-coef"),
        (DenseConfig(loss_penalty=-1.0), "--loss-penalty"),
        (RecipeConfig(lr=-1.0), "--lr"),
        (RecipeConfig(shaping="sparse"), "--shaping"),
        (RecipeConfig(opponents={"champion": 1.0}), "--opponents"),
        (RecipeConfig(opponents={"latest": 2.0}), "--opponents"),
        (RecipeConfig(opponents_late={"still": 1.0}), "--opponents-late-steps"),
        (RecipeConfig(dense=DenseConfig(zero_sum_shaping=True)), "--zero-sum-shaping"),
        (RecipeConfig(dense=DenseConfig(push_coef=math.nan)), "--push-coef"),
        (RecipeConfig(minibatches=7), "--minibatches"),
        (RunConfig(run_id="a b"), "--run-id"),
        (RunConfig(run_id="r", seed=-1), "--seed"),
        (RunConfig(run_id="r", league=""), "--league"),
        (ClusterConfig(torch_threads=-1), "--torch-threads"),
        (ClusterConfig(backend="gpu"), "--backend"),
        (ClusterConfig(learner_gpus=math.inf), "--learner-gpus"),
    ],
)
def test_each_groups_check_names_the_bad_flag_and_value(group, flag):
    with pytest.raises(ValueError, match=f"^{flag} ") as error:
        group.validate()
    assert "got" in str(error.value)
    with pytest.raises(ValueError, match=f"^{flag} "):  # and the tree calls it
        in_tree(group).validate()


def in_tree(group) -> TrainConfig:
    """The default configuration with ``group`` in its place."""
    if isinstance(group, DenseConfig):
        return dataclasses.replace(TrainConfig(), recipe=RecipeConfig(dense=group))
    name = {AlgoConfig: "algo", RecipeConfig: "recipe", RunConfig: "run", ClusterConfig: "cluster"}[type(group)]
    return dataclasses.replace(TrainConfig(), **{name: group})


@pytest.mark.parametrize(
    "changes, flag",
    [
        (dict(num_workers=17), "--num-workers"),
        (dict(total_steps=100), "--total-steps"),
        (dict(backend="warp", opponents_late="still=1", opponents_late_steps=10), "--opponents-late"),
        (dict(backend="warp", opponents="history=1", history_weighting="pfsp"), "--history-weighting"),
    ],
)
def test_the_checks_across_groups_name_the_bad_flag(changes, flag):
    with pytest.raises(ValueError, match=f"^{flag} "):
        TrainConfig().replace(**changes).validate()
