"""One active-reward-learning run with its run directory: what the trainer and benchmarks call.

A run is the learner of :mod:`rewardgp.active` for a number of iterations, plus an oracle
run with the same seed (REPS on the true reward, the ceiling), evaluated on fresh rollouts,
with TensorBoard events, a checkpoint after every iteration and ``summary.json`` at the
end. ``resume=True`` continues a stopped run from its last checkpoint to the same result
as an uninterrupted one.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from rewardgp.active import ActiveConfig, ActiveRewardLearner, IterationStats
from rewardgp.logging import RunLogger, atomic_save, load_checkpoint, write_json
from rewardgp.models import RewardGP
from rewardgp.raters.store import RatingStore
from rewardgp.tasks.base import EpisodicTask

CHECKPOINT = "checkpoint.pt"
STORE = "ratings.sqlite"


def _history_row(stats: IterationStats) -> dict[str, Any]:
    row = asdict(stats)
    row.update(row.pop("hyperparameters"))
    return row


def run_learner(
    learner: ActiveRewardLearner,
    *,
    iterations: int,
    run_dir: Path,
    resume: bool,
    tag: str,
    plot_every: int = 0,
    progress: bool = True,
    on_iteration: Callable[[ActiveRewardLearner, IterationStats], None] | None = None,
) -> dict[str, Any]:
    """Run (or resume) one learner for ``iterations``, checkpointing after each.

    Returns ``{"history": [...], "initial_true_return": float}``; the history holds one row
    per iteration with the true return of the policy after it.
    """
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / CHECKPOINT
    state = load_checkpoint(path) if resume else None
    stored = learner.store is not None and not learner.store.is_empty()
    if state is None and (path.exists() or stored) and not resume:
        raise ValueError(f"{run_dir} already holds a run; pass resume=true to continue it, or use another run_dir")
    if state is not None:
        learner.load_state_dict(state["learner"])
        history, initial = state["history"], state["initial_true_return"]
    else:
        history, initial = [], learner.evaluate()
    logger = RunLogger(run_dir, purge_step=learner.iteration if state is not None else None)
    # Redrawn in place on a terminal; in a log file (nohup, Slurm) one line every 30 s instead of hundreds.
    interactive = getattr(sys.stderr, "isatty", lambda: False)()
    bar = tqdm(
        total=iterations,
        initial=learner.iteration,
        desc=tag,
        disable=not progress,
        dynamic_ncols=True,
        mininterval=0.1 if interactive else 30.0,
    )
    try:
        while learner.iteration < iterations:
            stats = learner.step()
            stats.true_return = learner.evaluate()
            history.append(_history_row(stats))
            step = stats.iteration
            logger.scalars(
                {
                    "return/true": stats.true_return,
                    "return/predicted": stats.predicted_return,
                    "queries/total": stats.queries,
                    "queries/new_ratings": stats.new_ratings,
                    "reps/eta": stats.eta,
                    "reps/kl": stats.reps_kl,
                    "policy/kl": stats.policy_kl,
                    "policy/entropy": stats.entropy,
                    **{f"gp/{k}": v for k, v in stats.hyperparameters.items()},
                },
                step,
            )
            if plot_every and (step % plot_every == 0 or learner.iteration == iterations):
                batch = learner.rollouts[learner.library.rollout_ids[learner.batches[-1][1]]]
                logger.figure("rollouts", learner.task.plot(batch), step)
            atomic_save({"learner": learner.state_dict(), "history": history, "initial_true_return": initial}, path)
            if on_iteration is not None:
                on_iteration(learner, stats)
            bar.set_postfix(ret=f"{stats.true_return:.3f}", queries=stats.queries, refresh=False)
            bar.update(1)
    finally:
        bar.close()
        logger.close()
    return {"history": history, "initial_true_return": initial}


def ratings_to_close(
    history: list[dict[str, Any]], *, initial: float, target: float, fraction: float = 0.95
) -> int | None:
    """Ratings asked when the true return first closed ``fraction`` of the gap initial -> target.

    Rewards are negative costs, so gaps are compared, not ratios of returns.
    """
    gap = target - initial
    for row in history:
        if gap <= 0 or row["true_return"] - initial >= fraction * gap:
            return int(row["queries"])
    return None


def run_experiment(
    task: EpisodicTask,
    rater: Any,
    config: ActiveConfig,
    *,
    seed: int,
    iterations: int,
    run_dir: str | Path,
    resume: bool = False,
    oracle: bool = True,
    plot_every: int = 5,
    progress: bool = True,
    hparams: dict[str, Any] | None = None,
    on_iteration: Callable[[ActiveRewardLearner, IterationStats], None] | None = None,
    store: RatingStore | None = None,
    reward_model: RewardGP | None = None,
) -> dict[str, Any]:
    """A full run: the learner, the oracle with the same seed, ``summary.json``.

    Args:
        task: The task.
        rater: The rater (``rate(rollouts) -> ratings``).
        config: The learner's configuration.
        seed: The seed of both runs.
        iterations: Policy updates.
        run_dir: Where everything goes (the oracle under ``run_dir/oracle``).
        resume: Continue from the checkpoints found there (a fresh start where there are none).
        oracle: Also run the oracle (``oracle_true_return`` is ``None`` otherwise).
        plot_every: Log a figure of sampled rollouts every this many iterations (0: never).
        progress: Show tqdm progress bars.
        hparams: Extra configuration to record in TensorBoard's HParams tab.
        on_iteration: Called after each learner iteration (after its checkpoint).
        store: The learner's rating store; by default ``run_dir/ratings.sqlite``, opened here
            and closed at the end. Every rollout, question and answer goes there before the
            learner uses it, so that a run killed at any moment resumes (``resume=True``)
            without losing a rating or asking a question twice.
        reward_model: A fitted reward model the learner starts from (reward transfer; see
            :class:`~rewardgp.active.ActiveRewardLearner`); the oracle does not use it.

    Returns:
        The summary written to ``run_dir/summary.json``.
    """
    run_dir = Path(run_dir)
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1; got {iterations}")
    start = time.perf_counter()
    own_store = store is None
    store = RatingStore(run_dir / STORE) if own_store else store
    try:
        if resume or store.is_empty():
            store.bind_run(config=asdict(config), seed=seed, iterations=iterations)
        learner = ActiveRewardLearner(task, rater, config, seed=seed, store=store, reward_model=reward_model)
        result = run_learner(
            learner,
            iterations=iterations,
            run_dir=run_dir,
            resume=resume,
            tag=config.acquisition,
            plot_every=plot_every,
            progress=progress,
            on_iteration=on_iteration,
        )
    finally:
        if own_store:
            store.close()
    oracle_result = None
    if oracle and config.acquisition != "oracle":
        oracle_cfg = ActiveConfig(**{**asdict(config), "acquisition": "oracle"})
        oracle_learner = ActiveRewardLearner(task, None, oracle_cfg, seed=seed)
        oracle_result = run_learner(
            oracle_learner,
            iterations=iterations,
            run_dir=run_dir / "oracle",
            resume=resume,
            tag="oracle",
            plot_every=0,
            progress=progress,
        )
    history = result["history"]
    initial = result["initial_true_return"]
    final = history[-1]["true_return"]
    oracle_final = oracle_result["history"][-1]["true_return"] if oracle_result else None
    if config.acquisition == "oracle":
        oracle_final = final
    summary: dict[str, Any] = {
        "acquisition": config.acquisition,
        "threshold": config.threshold,
        "seed": seed,
        "iterations": iterations,
        "queries": learner.num_queries,
        "ratings": learner.library.num_rated,
        "initial_true_return": initial,
        "true_return": final,
        "oracle_true_return": oracle_final,
        "gap_closed": None,
        "ratings_to_95": None,
        "candidates": config.candidates,
        "top_k": config.top_k,
        "config": asdict(config),
    }
    if oracle_final is not None and oracle_final != initial:
        summary["gap_closed"] = (final - initial) / (oracle_final - initial)
        summary["ratings_to_95"] = ratings_to_close(history, initial=initial, target=oracle_final)
    write_json(run_dir / "summary.json", summary)
    write_json(
        run_dir / "history.json", {"learner": history, "oracle": oracle_result["history"] if oracle_result else None}
    )
    write_json(run_dir / "timing.json", {"seconds_this_session": time.perf_counter() - start})
    with RunLogger(run_dir) as logger:
        metrics = {
            "final/true_return": final,
            "final/queries": float(learner.num_queries),
            "final/gap_closed": summary["gap_closed"] if summary["gap_closed"] is not None else math.nan,
        }
        logger.hparams({**asdict(config), "seed": seed, "iterations": iterations, **(hparams or {})}, metrics)
    return summary
