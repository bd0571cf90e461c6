"""Training runs in a child process: it never stalls the control loop.

The child opens the database itself, loads the runs' samples, cross-validates and fits the model,
stores the artifact and reports progress in its training-run row. It runs at a lower priority with
one thread. One trains at a time; the others wait in a bounded queue (app/jobs/queue.py), and a
start beyond it is refused. If it dies, the parent marks the training run failed. It never
outlives the server (app/jobs/child.py): a server that stops, or is killed, leaves no training
behind, and a training run it left queued or running is marked failed when it stops or, at the
latest, when the next server starts.
"""

from __future__ import annotations

import math
import tempfile
import threading
import time
import traceback
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from sqlmodel import Session, col, select, update

from app.jobs.child import Children, background_priority
from app.jobs.queue import JobQueue, QueueFull, retry_after
from app.tables import ModelRow, Run, TrainingRun, TrainingStatus

# --- progress ------------------------------------------------------------------------------------
# What every training run's progress carries (and the /ws/events "training" messages): the stage
# (queued, loading, cross-validation, final fit, done), the fold (null while the folds of the
# cross-validation train together as one batched model, and outside it), the folds, the epoch of
# the stage, its epochs, the fraction of the whole job done (0..1) and the seconds left (null until
# the rate is known).
PROGRESS_KEYS = ("stage", "fold", "folds", "epoch", "epochs", "fraction", "eta_s")
CV_MIN_TRIALS = 3  # leave-one-trial-out needs a test, a validation and a training trial
PREDICTION_POINTS = 3000  # at most this many points per held-out trial's predicted F_h,n


def initial_progress(n_runs: int, epochs: int) -> dict[str, Any]:
    return {
        "stage": "queued",
        "fold": None,
        "folds": n_runs if n_runs >= CV_MIN_TRIALS else 0,
        "epoch": 0,
        "epochs": epochs,
        "fraction": 0.0,
        "eta_s": None,
    }


def progress_of(tr: TrainingRun) -> dict[str, Any]:
    """A training run's progress with every key of PROGRESS_KEYS (rows from before some were
    kept get them: a completed run is wholly done)."""
    got = dict(tr.progress or {})
    base = initial_progress(len(tr.run_ids or []), int((tr.settings or {}).get("epochs", 0)))
    if tr.status == TrainingStatus.COMPLETED.value:
        base.update(stage="done", fraction=1.0, eta_s=0.0)
    return {**base, **got}


def _set_progress(engine: Any, tr_id: int, **values: Any) -> None:
    with Session(engine) as s:
        tr = s.get(TrainingRun, tr_id)
        if tr is None:
            return
        tr.progress = {**(tr.progress or {}), **values}
        s.add(tr)
        s.commit()


class ProgressMeter:
    """The fraction of a training job done and the time left, from the rate so far.

    The job's epochs are weighed by what one costs: SGD steps (the largest training set over 32)
    times (1 + networks trained together); measured on this kind of machine, a batched step of K
    networks costs about (1 + K) times a fixed overhead."""

    def __init__(self, cv_weight: float, fit_weight: float, epochs: int) -> None:
        self.weights = {"cross-validation": cv_weight, "final fit": fit_weight}
        self.epochs = epochs
        self.total = (cv_weight + fit_weight) * epochs
        self.started = time.monotonic()

    @classmethod
    def for_trials(cls, sizes: list[int], epochs: int, batch: int) -> ProgressMeter:
        n = len(sizes)
        cv = 0.0
        if n >= CV_MIN_TRIALS:
            # Fold i tests trial i, validates on i + 1 and trains on the rest.
            largest = max(sum(sizes) - sizes[i] - sizes[(i + 1) % n] for i in range(n))
            cv = math.ceil(largest / batch) * (1 + n)
        fit = math.ceil((sum(sizes) - sizes[-1]) / batch) * 2
        return cls(float(cv), float(fit), epochs)

    def at(self, stage: str, epoch: int) -> tuple[float, float | None]:
        """(fraction done, seconds left) after `epoch` epochs of `stage`."""
        done = 0.0
        for name, w in self.weights.items():
            if name == stage:
                done += w * epoch
                break
            done += w * self.epochs
        fraction = min(done / self.total, 1.0) if self.total > 0 else 0.0
        if fraction <= 0.0:
            return 0.0, None
        elapsed = time.monotonic() - self.started
        return fraction, elapsed * (1.0 - fraction) / fraction


def bucket_means(
    t_s: np.ndarray, values: list[np.ndarray], max_points: int
) -> tuple[np.ndarray, list[np.ndarray]]:
    """Means of consecutive groups of equal size (the last may be shorter), at most `max_points`
    of them: times and each series alike."""
    n = len(t_s)
    k = max(1, math.ceil(n / max_points))
    if k == 1:
        return t_s, values
    starts = np.arange(0, n, k)
    counts = np.diff(np.r_[starts, n])

    def mean(v: np.ndarray) -> np.ndarray:
        out: np.ndarray = np.add.reduceat(v, starts) / counts
        return out

    return mean(t_s), [mean(v) for v in values]


def cv_for_the_page(cv: dict[str, Any], run_ids: list[int]) -> dict[str, Any]:
    """The cross-validation as stored, each fold also numbered (from 1), with the runs it held out
    and the model's RMSE under "model" beside the baselines' (fold i holds out the i-th run)."""
    folds = []
    for i, f in enumerate(cv.get("folds", [])):
        rmse = dict(f["rmse"])
        folds.append(
            {**f, "fold": i + 1, "held_out": [run_ids[i]], "rmse": {"model": rmse["mlp"], **rmse}}
        )
    return {**cv, "folds": folds}


def predictions_for_the_page(
    trials: list[Any], preds: list[tuple[str, np.ndarray, np.ndarray]], run_ids: list[int]
) -> dict[str, Any]:
    """Predicted against measured F_h,n (N, −z) of each held-out trial on its own cell time, as
    bucket means of at most PREDICTION_POINTS points (the trials are at the training rate)."""
    out = []
    for i, (trial, (_, measured, predicted)) in enumerate(zip(trials, preds, strict=True)):
        t, (m, p) = bucket_means(trial.t_s, [-measured[:, 2], -predicted[:, 2]], PREDICTION_POINTS)
        out.append(
            {
                "run_id": run_ids[i],
                "fold": i + 1,
                "t_s": np.round(t, 4).tolist(),
                "measured_fh_n": np.round(m, 4).tolist(),
                "predicted_fh_n": np.round(p, 4).tolist(),
            }
        )
    return {"trials": out}


def child_main(db_url: str, tr_id: int) -> None:
    """Entry point of the training process."""
    background_priority()
    from app.db import make_engine
    from app.services import load_rows
    from app.usecases.runfile import to_columns
    from models.artifact import save
    from models.cv import cross_validate, force_summary
    from models.features import FeatureSet
    from models.learn import load_trials, train_artifact
    from models.train import TrainSettings

    engine = make_engine(db_url)
    try:
        with Session(engine) as s:
            tr = s.get(TrainingRun, tr_id)
            if tr is None or tr.status not in ACTIVE:  # cancelled or failed before it began
                return
            tr.status = TrainingStatus.RUNNING.value
            tr.progress = {**(tr.progress or {}), "stage": "loading"}
            s.add(tr)
            s.commit()
            settings = TrainSettings(**tr.settings)
            fs = FeatureSet(tr.features)
            run_ids = [int(i) for i in tr.run_ids]
            runs = []
            for rid in tr.run_ids:
                run = s.get(Run, rid)
                if run is None:
                    raise ValueError(f"run {rid} no longer exists")
                rows = load_rows(s, rid)
                runs.append((f"run{rid}", to_columns(rows), dict(run.meta or {})))
        trials, metas = load_trials(runs)
        meter = ProgressMeter.for_trials(
            [len(t) for t in trials], settings.epochs, settings.batch_size
        )
        folds = len(trials) if len(trials) >= CV_MIN_TRIALS else 0

        def progress(stage: str) -> Any:
            def report(epoch: int, epochs: int, train: Any, val: Any) -> None:
                if epoch % 5 == 0 or epoch == epochs:
                    fraction, eta_s = meter.at(stage, epoch)
                    _set_progress(
                        engine,
                        tr_id,
                        stage=stage,
                        fold=None,  # the folds train together: no one of them is under way
                        folds=folds,
                        epoch=epoch,
                        epochs=epochs,
                        fraction=fraction,
                        eta_s=eta_s,
                        train_loss=[float(v) for v in train],
                        val_loss=[float(v) for v in val],
                    )

            return report

        cv: dict[str, Any] = {}
        predictions: dict[str, Any] | None = None
        if folds:
            preds: list[tuple[str, Any, Any]] = []
            result = cross_validate(
                trials, fs, settings, progress("cross-validation"), predictions=preds
            )
            cv = cv_for_the_page(result.as_dict(), run_ids)
            predictions = predictions_for_the_page(trials, preds, run_ids)
            _set_progress(engine, tr_id, fold_rmse=[f["rmse"] for f in cv["folds"]])
        art = train_artifact(trials, metas, fs, settings, progress("final fit"))
        art.metrics["cv"] = cv.get("per_surface", {})
        art.metrics["cv_force"] = force_summary(cv.get("folds", []))
        with tempfile.TemporaryDirectory() as tmp:
            path = save(art, Path(tmp) / "model.npz")
            blob = path.read_bytes()
        with Session(engine) as s:
            model = ModelRow(features=fs.value, meta=art.metadata(), artifact=blob)
            s.add(model)
            s.commit()
            s.refresh(model)
            tr2 = s.get(TrainingRun, tr_id)
            if tr2 is not None:
                tr2.status = TrainingStatus.COMPLETED.value
                tr2.model_id = model.id
                tr2.cv = cv
                tr2.predictions = predictions
                done = {"stage": "done", "fraction": 1.0, "eta_s": 0.0}
                tr2.progress = {**(tr2.progress or {}), **done}
                tr2.ended_at = datetime.now(UTC)
                s.add(tr2)
                s.commit()
    except Exception as exc:
        with Session(engine) as s:
            tr3 = s.get(TrainingRun, tr_id)
            if tr3 is not None:
                tr3.status = TrainingStatus.FAILED.value
                tr3.error = f"{type(exc).__name__}: {exc}"
                tr3.ended_at = datetime.now(UTC)
                s.add(tr3)
                s.commit()
        traceback.print_exc()
    finally:
        engine.dispose()


ACTIVE = (TrainingStatus.QUEUED.value, TrainingStatus.RUNNING.value)
SERVER_STOPPED = "the server stopped while it was training"


def fail_abandoned(engine: Any) -> int:
    """At start: training runs a stopped server left queued or running have failed. Their process
    ended with that server, so nothing will finish them. Returns how many."""
    with Session(engine) as s:
        rows = s.exec(select(TrainingRun).where(col(TrainingRun.status).in_(ACTIVE))).all()
        for tr in rows:
            tr.error = f"{SERVER_STOPPED} (found {tr.status} at the next start)"
            tr.status = TrainingStatus.FAILED.value
            tr.ended_at = datetime.now(UTC)
            s.add(tr)
        s.commit()
        return len(rows)


class TrainingManager:
    """Starts, watches and cancels training processes: one trains at a time, and the runs started
    meanwhile wait their turn in a bounded queue (`Settings.training_queue`), each "queued" until
    its process starts."""

    def __init__(self, engine: Any, db_url: str) -> None:
        self.engine = engine
        self.db_url = db_url
        self._children = Children()
        self.queue = JobQueue(self._spawn, self._not_started)
        self._starting = threading.Lock()  # a start's check, row and place as one step
        self.listeners: list[Any] = []
        self._last_seen: dict[int, tuple[str, str, int]] = {}

    def start(self, limit: int, record: Callable[[], int]) -> int:
        """Record a training run (`record` stores its row and returns its id) and start it, or
        queue it behind the one that trains. QueueFull, with nothing recorded, when one trains and
        `limit` wait. Starts are made one at a time, so the queue's order is the rows' order."""
        with self._starting:
            full = self.queue.full(limit)
            if full is not None:
                eta = retry_after(self._eta_of(self.queue.occupancy().running))
                raise QueueFull("training", *full, "POLISHCELL_TRAINING_QUEUE", eta)
            tr_id = record()
            self._last_seen[tr_id] = ("", "", -1)
            started = self.queue.add(tr_id)
        if started:
            self._mark_running(tr_id)
        return tr_id

    def cancel(self, tr_id: int) -> bool:
        """Cancel a queued training run (it leaves the queue) or a running one (its process
        ends, the next starts); False when it is neither."""
        if self.queue.remove(tr_id):
            self._end_row(tr_id, TrainingStatus.CANCELLED)
            return True
        if not self._children.end(tr_id):
            # Not running, or its process had just exited unseen by the watcher: what it left
            # unfinished failed, and the queue goes on.
            self._end_row(tr_id, TrainingStatus.FAILED, "the training process had exited")
            self._next_after(tr_id)
            return False
        self._end_row(tr_id, TrainingStatus.CANCELLED)
        self._next_after(tr_id)
        return True

    def _spawn(self, tr_id: int) -> None:
        self._children.spawn(tr_id, child_main, self.db_url, tr_id)

    def _not_started(self, tr_id: int, exc: Exception) -> None:
        self._end_row(tr_id, TrainingStatus.FAILED, f"the training process did not start: {exc}")

    def _next_after(self, tr_id: int) -> None:
        nxt = self.queue.ended(tr_id)
        if nxt is not None:
            self._mark_running(nxt)

    def _mark_running(self, tr_id: int) -> None:
        """Its process is started: "running" from now (the child says so too once it has loaded;
        a row that has moved on meanwhile keeps its state)."""
        with Session(self.engine) as s:
            s.exec(
                update(TrainingRun)
                .where(col(TrainingRun.id) == tr_id)
                .where(col(TrainingRun.status) == TrainingStatus.QUEUED.value)
                .values(status=TrainingStatus.RUNNING.value)
            )
            s.commit()

    def _eta_of(self, tr_id: int | None) -> float | None:
        """The seconds the training run has left, as its progress estimates; None if unknown."""
        if tr_id is None:
            return None
        with Session(self.engine) as s:
            tr = s.get(TrainingRun, tr_id)
            eta = progress_of(tr).get("eta_s") if tr is not None else None
        return float(eta) if isinstance(eta, int | float) else None

    def _end_row(self, tr_id: int, status: TrainingStatus, error: str = "") -> None:
        """End a training run that is still active (one that finished keeps its result)."""
        with Session(self.engine) as s:
            tr = s.get(TrainingRun, tr_id)
            if tr is not None and tr.status in ACTIVE:
                tr.status = status.value
                tr.error = error or tr.error
                tr.ended_at = datetime.now(UTC)
                s.add(tr)
                s.commit()

    def report(self) -> None:
        """Announce progress and state changes of the training runs being watched."""
        watched = self._children.watched()
        ids = watched + [i for i in list(self._last_seen) if i not in watched]
        if not ids or not self.listeners:
            return
        with Session(self.engine) as s:
            for tr_id in ids:
                tr = s.get(TrainingRun, tr_id)
                if tr is None:
                    continue
                progress = progress_of(tr)
                key = (tr.status, str(progress["stage"]), int(progress["epoch"] or 0))
                if self._last_seen.get(tr_id) == key:
                    continue
                self._last_seen[tr_id] = key
                msg = {
                    "type": "training",
                    "training_run_id": tr_id,
                    "status": tr.status,
                    **{k: progress[k] for k in PROGRESS_KEYS},
                    "model_id": tr.model_id,
                }
                for fn in list(self.listeners):
                    fn(msg)
                if tr.status not in ACTIVE:
                    self._last_seen.pop(tr_id, None)

    def reap(self) -> None:
        """A child that exited without finishing its row has failed (a crash, a kill); either
        way the next queued run starts."""
        for tr_id, code in self._children.reap():
            self._end_row(
                tr_id, TrainingStatus.FAILED, f"the training process exited with code {code}"
            )
            self._next_after(tr_id)

    def close(self) -> None:
        """The server stops: its training processes end with it, and their runs fail, the queued
        ones too."""
        for tr_id in self.queue.clear():
            self._end_row(tr_id, TrainingStatus.FAILED, SERVER_STOPPED)
        for tr_id in self._children.close():
            self._end_row(tr_id, TrainingStatus.FAILED, SERVER_STOPPED)


def artifact_from_blob(blob: bytes) -> Any:
    from models.artifact import load

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "model.npz"
        path.write_bytes(blob)
        return load(path)
