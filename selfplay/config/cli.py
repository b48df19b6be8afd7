"""The trainer's command line: ``TrainConfig``'s fields as flags, made by ``tyro``, with a preset's defaults.

``--algo`` and ``--settings`` pick the defaults of every other flag (``selfplay.presets.preset``); they are
read first, by a small argparse pass (``_PRESET_FLAGS``), because the defaults tyro shows and fills in
depend on them while ``--algo`` is itself a field of the configuration (tyro's own choice among
defaults, ``tyro.extras.overridable_config_cli``, is a subcommand: ``train.py pc-fast --lr ...``, not
the flags the Makefile, the docs and the tests use).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from typing import Annotated, Literal

import tyro

from selfplay.config.groups import ALGORITHMS
from selfplay.config.tree import TrainConfig

SettingsName = Literal["paper", "small-budget", "fast", "selfplay"]


@dataclasses.dataclass
class TrainCommand:
    """What ``selfplay/train.py`` is asked: where to run, what after, and the run's configuration."""

    config: Annotated[TrainConfig, tyro.conf.OmitArgPrefixes, tyro.conf.arg(name="")]
    local: bool = False
    """Run in this one process (no Ray)."""
    dashboard: bool = False
    """When this command starts Ray itself (no RAY_ADDRESS): start Ray's dashboard too (on 127.0.0.1). Off by default: a laptop run pays for none of its processes."""
    final_eval: bool = False
    """After training: the final snapshot against still and random (deterministic actions) and a GIF of a game against still."""
    final_eval_games: int = 30
    """Games of each of --final-eval's matches (30: the learning goal's count)."""
    final_eval_max_steps: int = 500
    """Step limit of --final-eval's games and of its replay (500: the learning goal's)."""
    settings: SettingsName = "paper"
    """Named preset on top of --algo's paper preset: paper (none), small-budget, fast (the recipe that learns within 10M steps, mostly against a still ant) or selfplay (self-play alone: the latest policy and its own history; see docs/learning.md)."""


PROG = "selfplay/train.py"


def parse_args(argv=None) -> tuple[TrainConfig, TrainCommand]:
    """The configuration asked for on the command line: the preset of --algo and --settings, then each flag.

    A bad value (of a type, a choice, or a rule of ``TrainConfig.validate``) exits with status 2 and a
    message naming the flag, as argparse does.
    """
    from selfplay.presets import SETTINGS, preset  # here: the presets are built of the tree this package holds

    argv = sys.argv[1:] if argv is None else list(argv)
    chosen, _ = _PRESET_FLAGS.parse_known_args(argv)
    algo = chosen.algo if chosen.algo in ALGORITHMS else "pc"  # else tyro refuses it below, naming --algo
    settings = chosen.settings if chosen.settings in SETTINGS else "paper"
    defaults = preset(algo, settings)
    defaults.run.run_id = ""  # made from the algorithm and seed parsed (TrainConfig.__post_init__)
    command = tyro.cli(
        TrainCommand,
        args=argv,
        prog=PROG,
        default=TrainCommand(defaults, settings=settings),
        description="Self-play training of sumo ants with policy consolidation or a PPO baseline.",
    )
    try:
        command.config.validate()
        for name, value in (
            ("--final-eval-games", command.final_eval_games),
            ("--final-eval-max-steps", command.final_eval_max_steps),
        ):
            if value < 1:
                raise ValueError(f"{name} must be at least 1, got {value}")
    except ValueError as error:
        print(f"usage: {PROG} [-h] [OPTIONS]\n{PROG}: error: {error}", file=sys.stderr)
        raise SystemExit(2) from None
    return command.config, command


_PRESET_FLAGS = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
"""Reads the two flags that choose the defaults of every other one, before the command line is parsed."""
_PRESET_FLAGS.add_argument("--algo")
_PRESET_FLAGS.add_argument("--settings")
