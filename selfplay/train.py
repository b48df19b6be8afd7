"""Self-play training of sumo ants with policy consolidation or a PPO baseline.

    python selfplay/train.py --local                       # one process, the PC preset
    python selfplay/train.py --local --algo clip --total-steps 2000000
    python selfplay/train.py --local --run-id pc-seed0 --resume

Every flag is a field of ``selfplay.config.TrainConfig`` (``--help`` lists them with the
preset's defaults); a bad value is refused before anything starts. The project is imported as
installed (``make venv`` installs this checkout in place; a Ray job's ``--working-dir`` comes first
on its ``PYTHONPATH``). Progress is printed after
each update and written to TensorBoard; snapshots go to the league store (``--league``).
"""

from __future__ import annotations

import os
import signal
import sys

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from selfplay.config import OPPONENT_KINDS, TrainConfig, parse_args


def format_levels(values) -> str:
    return "[" + " ".join(f"{v:.2g}" for v in values) + "]"


def progress_line(report, config: TrainConfig) -> str:
    g, m = report.games, report.learner
    seconds = report.collect_seconds + report.update_seconds
    line = (
        f"update {report.update}/{config.num_updates}  steps {report.steps:,}  "
        f"{config.recipe.batch_steps / seconds:,.0f} steps/s (sampling {config.recipe.batch_steps / report.sampling_seconds:,.0f}, "
        f"update {report.update_seconds:.1f}s)  alpha {g['alpha']:.2f}  "
        f"games {g['games']}: win {g['win_rate']:.2f} draw {g['draw_rate']:.2f} loss {g['loss_rate']:.2f} "
        f"len {g['episode_length']:.0f}\n"
        f"  loss {m.loss:.3g}  pg {m.policy_loss:.3g}  kl_pen {m.kl_penalty:.3g}  "
        f"vf {m.value_loss:.3g}  ent {m.entropy:.3g}  beta {m.beta:.3g}"
        + (f"  bound {m.bound_loss:.3g}" if config.recipe.action_bound_coef else "")
        + (f"  lr {m.learning_rate:.3g}" if config.recipe.lr_schedule == "adaptive" else "")
        + "\n"
        f"  KL self {format_levels(m.kl_self)}"
    )
    if config.algo.num_policies > 1:
        line += f"  to_deeper {format_levels(m.kl_to_deeper)}  to_shallower {format_levels(m.kl_to_shallower)}"
    kinds = [k for k in OPPONENT_KINDS if f"vs_{k}_games" in g]
    if kinds and kinds != ["latest"]:  # after the first line: seat 0's score against each kind met
        first, rest = line.split("\n", 1)
        opponents = "  ".join(
            f"{k} {g[f'vs_{k}_score']:.2f} (draw {g[f'vs_{k}_draw_rate']:.2f}, {g[f'vs_{k}_games']})" for k in kinds
        )
        if "vs_history_hardest_score" in g:  # the running score against the snapshot it beats least
            opponents += f"  hardest past self {g['vs_history_hardest_score']:.2f}"
        line = first + "\n  opponents: " + opponents + "\n" + rest
    terms = {k[len("shaping_") :]: v for k, v in g.items() if k.startswith("shaping_") and k != "shaping_return"}
    if terms and config.recipe.shaping == "dense":
        line += "\n  shaping per step: " + "  ".join(f"{k} {v:.3g}" for k, v in terms.items())
    return line


class StopRequest:
    """Set by SIGTERM or SIGINT: the trainer saves after the update under way and exits cleanly.

    A second signal stops at once: it raises ``SystemExit`` (exit status 128 + the signal's
    number) where the program is, so that a file being written is removed rather than left half
    written (the store's atomic write cleans up on any exception; a killed process could not).
    """

    def __init__(self):
        self.requested = False
        self.signum = 0

    def __call__(self, signum, frame):
        if self.requested:
            raise SystemExit(128 + signum)
        self.requested = True
        self.signum = signum
        print(
            f"\n{signal.Signals(signum).name}: saving after this update, then stopping (send it again to stop at once)",
            file=sys.stderr,
            flush=True,
        )

    def install(self) -> None:
        signal.signal(signal.SIGTERM, self)
        signal.signal(signal.SIGINT, self)

    def uninstall(self) -> None:
        """Python's own handlers again (after the training: a signal then stops at once)."""
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        signal.signal(signal.SIGINT, signal.default_int_handler)


def final_evaluation(config: TrainConfig, console: Console, games: int = 30, max_steps: int = 500) -> None:
    """The final snapshot against still and random (deterministic actions, the run's fall rule), and a GIF
    of one game against still beside the run's snapshots (``--final-eval``; by default 30 games, 500-step limit,
    as the learning goal counts)."""
    from league.match import PlayerSpec, load_player
    from league.replay import record_game, write_video
    from league.store import LeagueStore
    from league.tournament import plan_vs_reference, play_tournament

    store = LeagueStore(config.run.league, config.run.s3_endpoint)
    final = store.snapshots(config.run.run_id)[-1]
    for opponent in ("still", "random"):
        plan = plan_vs_reference(
            store, config.run.run_id, opponent, at=final.step, games=games, max_steps=max_steps, seed=config.run.seed
        )
        result = play_tournament(store, plan, progress=False)[0]
        console.print(
            f"final snapshot {result.player.label} vs {opponent}: score {result.score:.2f} "
            f"({result.wins} wins, {result.draws} draws, {result.losses} losses of {games}; "
            f"closest approach {result.closest_approach:.2f})"
        )
    path = (
        os.path.join(config.run.league, config.run.run_id, "final-vs-still.gif")
        if store.is_local
        else "final-vs-still.gif"
    )
    try:
        frames, outcome, steps = record_game(
            load_player(store, PlayerSpec(config.run.run_id, final.step)),
            load_player(store, PlayerSpec("still")),
            max_steps=max_steps,
            seed=config.run.seed,
            width=320,
            height=240,
            every=2,
            fall_z_offset=config.recipe.fall_z_offset,
        )
        write_video(frames, path, fps=25)
        console.print(f"replay of the final policy against still ({outcome} in {steps} steps): {path}")
    except Exception as error:  # rendering needs an OpenGL library; the scores above stand without it
        console.print(f"[yellow]no replay: rendering failed ({type(error).__name__}: {error})[/]")


def train(config: TrainConfig, use_ray: bool = False, console: Console | None = None) -> int:
    """Run ``config`` (in this process, or on the Ray cluster joined), with progress on the console and in
    TensorBoard. The workers and the learner are stopped however it ends.

    Returns the exit status: 0 when the run reached its budget, 128 + the signal's number when a
    signal stopped it early (its state saved): a run that is not finished does not report success.
    """
    from selfplay.backend import local_backend
    from selfplay.trainer import Trainer

    console = console or Console(soft_wrap=True)
    service = None
    if config.cluster.league_service and use_ray:
        import ray

        from services.league_service import NAMESPACE

        try:
            service = ray.get_actor(config.cluster.league_service, namespace=NAMESPACE)
        except ValueError:
            raise ValueError(
                f"--league-service: no actor named {config.cluster.league_service!r} on this Ray cluster "
                "(start it with python -m services.league_service)"
            ) from None
    if use_ray:
        from selfplay.distributed import ray_backend
    trainer = Trainer(config, backend=ray_backend if use_ray else local_backend)
    try:
        return run_with_progress(trainer, console, service)
    finally:
        trainer.close()


def run_with_progress(trainer, console: Console, service) -> int:
    """``trainer.run`` with a progress bar, a line per update, TensorBoard scalars; stops cleanly on a signal."""
    from torch.utils.tensorboard import SummaryWriter

    from selfplay.trainer import default_logdir, report_scalars

    config = trainer.config
    stop = StopRequest()
    stop.install()
    logdir = default_logdir(config, trainer.store)
    writer = SummaryWriter(logdir, purge_step=trainer.steps or None)
    where = f"{config.run.league}/{config.run.run_id}"
    console.print(
        f"[bold]{config.algo.algo}[/] run [bold]{config.run.run_id}[/]: {config.num_updates} updates of "
        f"{config.recipe.batch_steps:,} steps; snapshots in {where}; TensorBoard: {logdir}"
        + (f"; resumed at step {trainer.steps:,}" if config.run.resume else "")
    )
    if trainer.resume_warning:
        console.print(f"[yellow]warning:[/] {trainer.resume_warning}")
    columns = [
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("{task.completed:,}/{task.total:,} steps"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
    ]
    with Progress(*columns, console=console, disable=config.run.quiet) as progress:
        task = progress.add_task(
            "training", total=config.num_updates * config.recipe.batch_steps, completed=trainer.steps
        )

        def on_update(report, snapshot_path):
            for tag, value in report_scalars(report, config.recipe.batch_steps).items():
                writer.add_scalar(tag, value, report.steps)
            writer.flush()
            progress.update(task, completed=report.steps)
            if snapshot_path and service is not None:
                import ray

                ray.get(service.register_snapshot.remote(config.run.run_id, report.steps))
            for note in report.notes:
                progress.console.print(f"[yellow]  note: {note}[/]")
            if not config.run.quiet:
                progress.console.print(progress_line(report, config))
                if snapshot_path:
                    progress.console.print(f"  snapshot: {snapshot_path}")

        try:
            trainer.run(on_update=on_update, should_stop=lambda: stop.requested)
        finally:
            writer.close()
    if stop.requested:
        console.print(
            f"stopped at step {trainer.steps:,}; training state saved: continue with --run-id {config.run.run_id} --resume"
        )
    snapshots = trainer.store.snapshots(config.run.run_id)
    console.print(
        f"done: {trainer.steps:,} steps; {len(snapshots)} snapshots of run {config.run.run_id} in "
        f"{trainer.store.uri} (latest: {snapshots[-1].path if snapshots else 'none'})"
    )
    return 128 + stop.signum if stop.requested else 0


def main(argv=None) -> int:
    config, args = parse_args(argv)
    if not args.local:
        import ray

        if os.environ.get("RAY_ADDRESS"):  # the cluster of `ray job submit` (or one the user named)
            ray.init(log_to_driver=False)
        else:  # Ray of its own on this machine: node address 127.0.0.1, no dashboard unless asked
            ray.init(
                address="local", log_to_driver=False, include_dashboard=args.dashboard, _node_ip_address="127.0.0.1"
            )
    from league.arrays import CheckpointError
    from league.lease import RunBusyError
    from selfplay.trainer import TrainingDiverged

    try:
        status = train(config, use_ray=not args.local)
        if status == 0 and args.final_eval:
            final_evaluation(config, Console(soft_wrap=True), args.final_eval_games, args.final_eval_max_steps)
        return status
    except (FileExistsError, FileNotFoundError, ValueError, CheckpointError, RunBusyError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except TrainingDiverged as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    except Exception as error:  # the learner actor or the cluster died: say how to continue
        if not args.local and type(error).__module__.startswith("ray"):
            print(
                f"error: Ray failed ({type(error).__name__}: {error}); the run can continue from its last saved "
                f"state with --run-id {config.run.run_id} --resume",
                file=sys.stderr,
            )
            return 1
        raise


if __name__ == "__main__":
    sys.exit(main())
