"""Watch a game: render one sumo game between two players to an MP4 or a GIF, headless.

    python -m league.replay --player RUN[@STEP] --opponent RUN[@STEP]|random|still --out game.mp4
    python -m league.replay --player pc-seed0 --opponent still --out game.gif --max-steps 500

The frames are drawn offscreen (``envs.render``: the ``MUJOCO_GL`` backend if set, else EGL where it
works, else OSMesa) with the environment's tracking camera, which follows the midpoint of the two ants. MP4 is written
with imageio's ffmpeg (shipped by ``imageio-ffmpeg``), GIF with Pillow. The player is ant_0 (red),
the opponent ant_1 (teal); ``--policy-index`` picks a hidden policy of the player's cascade.
"""

from __future__ import annotations

import argparse
import os
import sys

import torch

from agent.features import time_left
from envs import sumo_ant_v0
from envs.render import RenderBackendError
from league.arrays import CheckpointError
from league.match import REFERENCE_PLAYERS, PlayerSpec, load_player
from league.store import LeagueStore, add_store_arguments
from league.tournament import training_fall_z_offset

MAX_SIZE = 4096
"""The largest frame side (every frame is kept in memory until the video is written)."""
MAX_STEPS = 100_000


def parse_player(text: str, store: LeagueStore, policy_index: int = 0) -> PlayerSpec:
    """A reference player (``random``, ``still``), ``RUN`` (its latest snapshot) or ``RUN@STEP``."""
    if text in REFERENCE_PLAYERS:
        return PlayerSpec(text)
    run, _, step = text.partition("@")
    if not store.has_run(run):
        raise ValueError(f"unknown run {run!r} in the league {store.uri!r} (runs: {', '.join(store.runs()) or 'none'})")
    steps = [s.step for s in store.snapshots(run)]
    if not steps:
        raise ValueError(f"run {run!r} has no snapshots")
    if not step:
        return PlayerSpec(run, steps[-1], policy_index)
    if not step.isdigit() or int(step) not in steps:
        raise ValueError(f"run {run!r} has no snapshot at step {step!r} (it has {steps})")
    return PlayerSpec(run, int(step), policy_index)


def record_game(
    player,
    opponent,
    *,
    max_steps: int = 500,
    seed: int = 0,
    width: int = 640,
    height: int = 480,
    every: int = 1,
    fall_z_offset: float = 0.0,
):
    """Frames (H, W, 3) of one game, and how it ended for the player."""
    env = sumo_ant_v0.parallel_env(
        max_cycles=max_steps,
        render_mode="rgb_array",
        render_width=width,
        render_height=height,
        fall_z_offset=fall_z_offset,
    )
    observations, _ = env.reset(seed=seed)
    generator = torch.Generator().manual_seed(seed)
    frames = [env.render()]
    infos = {}
    step = 0
    while env.agents:
        left = time_left(step, max_steps)
        actions = {
            "ant_0": player.act(observations["ant_0"][None], generator, time_left=left)[0],
            "ant_1": opponent.act(observations["ant_1"][None], generator, time_left=left)[0],
        }
        observations, _, _, _, infos = env.step(actions)
        step += 1
        if step % every == 0 or not env.agents:
            frames.append(env.render())
    env.close()
    return frames, infos["ant_0"]["outcome"], step


def write_video(frames, path: str, fps: float) -> None:
    """MP4 through imageio's ffmpeg, GIF through Pillow, by the file's extension."""
    extension = os.path.splitext(path)[1].lower()
    if extension == ".gif":
        from PIL import Image

        images = [Image.fromarray(frame) for frame in frames]
        images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    elif extension == ".mp4":
        import imageio.v2 as imageio

        with imageio.get_writer(path, fps=fps, codec="libx264", quality=7, macro_block_size=16) as writer:
            for frame in frames:
                writer.append_data(frame)
    else:
        raise ValueError(f"--out must end in .mp4 or .gif, got {path!r}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m league.replay", description=__doc__.split("\n\n")[0])
    parser.add_argument("--player", required=True, help="RUN, RUN@STEP, random or still (ant_0)")
    parser.add_argument("--opponent", required=True, help="RUN, RUN@STEP, random or still (ant_1)")
    parser.add_argument("--out", required=True, help="the video: .mp4 or .gif")
    add_store_arguments(parser)
    parser.add_argument("--max-steps", type=int, default=500, help="control steps before a draw (default 500)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the starting position")
    parser.add_argument("--policy-index", type=int, default=0, help="policy of the player's cascade (0: visible)")
    parser.add_argument("--stochastic", action="store_true", help="sample actions instead of playing the mean")
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--every", type=int, default=1, help="keep one frame in this many control steps")
    parser.add_argument(
        "--fall-z-offset",
        type=float,
        default=None,
        help="the fall rule (default: the one the player's run trained with; 0 for references)",
    )
    args = parser.parse_args(argv)
    for name, high in (("max_steps", MAX_STEPS), ("width", MAX_SIZE), ("height", MAX_SIZE), ("every", MAX_STEPS)):
        if not 1 <= getattr(args, name) <= high:
            parser.error(f"--{name.replace('_', '-')} must be between 1 and {high}, got {getattr(args, name)}")
    if os.path.splitext(args.out)[1].lower() not in (".mp4", ".gif"):
        parser.error(f"--out must end in .mp4 or .gif, got {args.out!r}")
    folder = os.path.dirname(os.path.abspath(args.out))
    if not os.path.isdir(folder) or not os.access(folder, os.W_OK):
        parser.error(f"--out {args.out!r}: the folder {folder} does not exist or cannot be written")
    try:
        store = LeagueStore(args.league, args.s3_endpoint)
        player = load_player(store, parse_player(args.player, store, args.policy_index), args.stochastic)
        opponent_spec = parse_player(args.opponent, store)
        opponent = load_player(store, opponent_spec, args.stochastic)
        fall_z_offset = args.fall_z_offset
        if fall_z_offset is None:
            runs = [s.run for s in (parse_player(args.player, store), opponent_spec) if not s.is_reference]
            fall_z_offset = training_fall_z_offset(store, runs) if runs else 0.0
    except (ValueError, CheckpointError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    try:  # the first frame is drawn before the first step: a backend that cannot draw stops it there
        frames, outcome, steps = record_game(
            player,
            opponent,
            max_steps=args.max_steps,
            seed=args.seed,
            width=args.width,
            height=args.height,
            every=args.every,
            fall_z_offset=fall_z_offset,
        )
    except RenderBackendError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    fps = sumo_ant_v0.SumoAntParallelEnv.metadata["render_fps"] / args.every
    write_video(frames, args.out, fps)
    print(f"{args.out}: {len(frames)} frames, {steps} steps; the player's {outcome}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
