"""The Ray Tune half of :mod:`experiments.sweep`: the trial in a worker, the driver's run.

Imported only where a sweep runs (it imports Ray); the rest of the project
never does.
"""

from __future__ import annotations

import importlib
import os
import shutil
from pathlib import Path

import ray
from ray import tune
from ray.tune.schedulers import ASHAScheduler, FIFOScheduler

from . import space as spaces

ROOT = Path(__file__).resolve().parent.parent


def trainable(config, *, experiment: str, space: spaces.Space, out: str, metric: str, mode: str,
              cpus: int):
    """One trial: the experiment's ``trial`` with the config's parameters, its reports to Tune."""
    import torch

    torch.set_num_threads(cpus)
    module = importlib.import_module(f"experiments.{experiment}")
    context = tune.get_context()
    log_dir = Path(out) / "tb" / context.get_trial_name()
    shutil.rmtree(log_dir, ignore_errors=True)  # a retried trial starts again from t = 0
    tries = Path(context.get_trial_dir()) / "attempts"
    attempt = int(tries.read_text()) + 1 if tries.exists() else 1
    tries.write_text(str(attempt))
    where = {"node_id": ray.get_runtime_context().get_node_id(), "pid": os.getpid(),
             "attempt": attempt}

    def report(figures):
        tune.report({**spaces.ranked(figures, metric, mode), **where})

    report({**module.trial(spaces.parameters_of(config, space), report, log_dir=log_dir),
            "final": True})


def trial_name(trial) -> str:
    return "trial_" + trial.trial_id.rsplit("_", 1)[-1]


#: a file the driver leaves in a trial's directory once the trial has ended (kept by
#: resume: a trial without it and without an error was interrupted)
ENDED = "ended"


class Progress(tune.Callback):
    """One line on stdout per trial that ends, is retried or fails; marks the ended."""

    def on_trial_complete(self, iteration, trials, trial, **info):
        Path(trial.path, ENDED).touch()
        result = trial.last_result or {}
        done = sum(Path(t.path, ENDED).exists() or t.status == "ERROR" for t in trials)
        how = ("diverged" if result.get("diverged") else "ran to its end" if result.get("final")
               else "stopped early")
        print(f"{trial_name(trial)} {how} at t = {result.get('time_s', 0):g} s  "
                  f"[{done}/{len(trials)}]")

    def on_trial_recover(self, iteration, trials, trial, **info):
        print(f"{trial_name(trial)} lost its worker: retried")

    def on_trial_error(self, iteration, trials, trial, **info):
        print(f"{trial_name(trial)} failed: {trial.num_failures} tries")


def run(experiment: str, space: spaces.Space, out: Path, *, metric: str, mode: str,
        num_samples: int = 1, scheduler: str = "fifo", grace_period: float = 2.0,
        reduction_factor: float = 3.0, address: str | None = None, cpus_per_trial: int = 1,
        max_failures: int = 2, resume: bool = False, callbacks=(),
        name: str = "sweep") -> list:
    """Run the sweep (Ray started here, or joined at ``address``); returns its trial rows.

    Tune keeps its state in ``out / 'ray' / name`` (``resume`` goes on from it).

    Where Ray is running in this process already (a test's cluster), the sweep
    uses it. ``callbacks``: more :class:`ray.tune.Callback` objects, run in
    this process.
    """
    # a trial reports the figures it has so far: the rank comes with the metric
    os.environ["TUNE_DISABLE_STRICT_METRIC_CHECKING"] = "1"
    os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "0")  # verbose=0 is quiet: the lines are ours
    started_here = not ray.is_initialized()
    if started_here:
        pythonpath = os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))
        ray.init(address=address, include_dashboard=False, log_to_driver=False,
                 logging_level="ERROR",
                 runtime_env={"env_vars": {"OMP_NUM_THREADS": str(cpus_per_trial),
                                           "PYTHONPATH": pythonpath,
                                           # no fork beside a worker's gRPC threads: a
                                           # trial builds the packages it needs itself
                                           "TORCHADP_BUILD_LATER": "0"}})
    try:
        fn = tune.with_resources(
            tune.with_parameters(trainable, experiment=experiment, space=space,
                                 out=str(out.resolve()), metric=metric, mode=mode,
                                 cpus=cpus_per_trial),
            {"cpu": cpus_per_trial})
        path = str((out / "ray" / name).resolve())
        if resume:
            tuner = tune.Tuner.restore(path, fn, resume_unfinished=True, resume_errored=True,
                                       param_space=space.param_space())
        else:
            chosen = (FIFOScheduler() if scheduler == "fifo" else ASHAScheduler(
                time_attr="time_s", max_t=1e9, grace_period=grace_period,
                reduction_factor=reduction_factor))
            tuner = tune.Tuner(
                fn, param_space=space.param_space(),
                run_config=tune.RunConfig(
                    name=name, storage_path=str((out / "ray").resolve()), verbose=0,
                    failure_config=tune.FailureConfig(max_failures=max_failures),
                    callbacks=[Progress(), *callbacks]),
                tune_config=tune.TuneConfig(
                    metric=spaces.RANK, mode=mode, scheduler=chosen, num_samples=num_samples,
                    reuse_actors=True,  # a worker imports torch and loads packages once
                    trial_name_creator=trial_name, trial_dirname_creator=trial_name))
        return rows(tuner.fit(), space)
    finally:
        if started_here:
            ray.shutdown()


#: what Tune adds to every result that a table of trials does not need
_TUNE_KEYS = {"timestamp", "date", "time_this_iter_s", "time_total_s", "time_since_restore",
              "iterations_since_restore", "training_iteration", "checkpoint_dir_name", "config",
              "experiment_tag", "hostname", "node_ip", "done", "should_checkpoint", "trial_id",
              "final", "attempt"}


def rows(results, space: spaces.Space) -> list:
    """A row per trial: its name, status, parameters, last figures, ``retries`` and error.

    ``status``: ``done`` (ran to its end), ``stopped`` (by the scheduler),
    ``error`` (failed ``max_failures + 1`` times) or ``interrupted`` (the sweep
    stopped before it ended: ``--resume``).
    """
    out = []
    for trial in results._experiment_analysis.trials:  # the trials' states: Tune's own record
        result = results._trial_to_result(trial)
        metrics = result.metrics or {}
        status = ("error" if trial.status == "ERROR" else "interrupted"
                  if not Path(trial.path, ENDED).exists() else "done"
                  if metrics.get("final") else "stopped")
        out.append({"trial": trial_name(trial), "status": status,
                    **spaces.parameters_of(trial.config, space),
                    **{k: v for k, v in metrics.items() if k not in _TUNE_KEYS},
                    "retries": max(metrics.get("attempt", 1), trial.num_failures + 1) - 1,
                    "error": None if result.error is None
                    else str(result.error).strip().splitlines()[-1]})
    return sorted(out, key=lambda r: r["trial"])
