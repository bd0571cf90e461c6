"""Training runs in a child process: it never stalls the control loop.

The child opens the database itself, loads the runs' samples, cross-validates and fits the model,
stores the artifact and reports progress in its training-run row. It runs at a lower priority with
one thread. If it dies, the parent marks the training run failed.
"""

from __future__ import annotations

import tempfile
import traceback
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from sqlmodel import Session

from app.jobs.child import Children, background_priority
from app.tables import ModelRow, Run, TrainingRun, TrainingStatus


def _set_progress(engine: Any, tr_id: int, **values: Any) -> None:
    with Session(engine) as s:
        tr = s.get(TrainingRun, tr_id)
        if tr is None:
            return
        tr.progress = {**(tr.progress or {}), **values}
        s.add(tr)
        s.commit()


def child_main(db_url: str, tr_id: int) -> None:
    """Entry point of the training process."""
    background_priority()
    from app.db import make_engine
    from app.services import load_rows
    from app.usecases.runfile import to_columns
    from models.artifact import save
    from models.cv import cross_validate
    from models.features import FeatureSet
    from models.learn import load_trials, train_artifact
    from models.train import TrainSettings

    engine = make_engine(db_url)
    try:
        with Session(engine) as s:
            tr = s.get(TrainingRun, tr_id)
            if tr is None:
                return
            tr.status = TrainingStatus.RUNNING.value
            s.add(tr)
            s.commit()
            settings = TrainSettings(**tr.settings)
            fs = FeatureSet(tr.features)
            runs = []
            for rid in tr.run_ids:
                run = s.get(Run, rid)
                if run is None:
                    raise ValueError(f"run {rid} no longer exists")
                rows = load_rows(s, rid)
                runs.append((f"run{rid}", to_columns(rows), dict(run.meta or {})))
        trials, metas = load_trials(runs)

        def progress(stage: str) -> Any:
            def report(epoch: int, epochs: int, train: Any, val: Any) -> None:
                if epoch % 5 == 0 or epoch == epochs:
                    _set_progress(
                        engine,
                        tr_id,
                        stage=stage,
                        epoch=epoch,
                        epochs=epochs,
                        train_loss=[float(v) for v in train],
                        val_loss=[float(v) for v in val],
                    )

            return report

        cv: dict[str, Any] = {}
        if len(trials) >= 3:
            cv = cross_validate(trials, fs, settings, progress("cross-validation")).as_dict()
            _set_progress(engine, tr_id, fold_rmse=[f["rmse"] for f in cv["folds"]])
        art = train_artifact(trials, metas, fs, settings, progress("final fit"))
        art.metrics["cv"] = cv.get("per_surface", {})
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


class TrainingManager:
    """Starts, watches and cancels training processes."""

    def __init__(self, engine: Any, db_url: str) -> None:
        self.engine = engine
        self.db_url = db_url
        self._children = Children()
        self.listeners: list[Any] = []
        self._last_seen: dict[int, tuple[str, int]] = {}

    def start(self, tr_id: int) -> None:
        self._last_seen[tr_id] = ("", -1)
        self._children.spawn(tr_id, child_main, self.db_url, tr_id)

    def cancel(self, tr_id: int) -> bool:
        if not self._children.end(tr_id):
            return False
        self._end_row(tr_id, TrainingStatus.CANCELLED)
        return True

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
                epoch = int((tr.progress or {}).get("epoch", 0))
                key = (tr.status, epoch)
                if self._last_seen.get(tr_id) == key:
                    continue
                self._last_seen[tr_id] = key
                msg = {
                    "type": "training",
                    "training_run_id": tr_id,
                    "status": tr.status,
                    "stage": (tr.progress or {}).get("stage"),
                    "epoch": epoch,
                    "epochs": (tr.progress or {}).get("epochs"),
                    "model_id": tr.model_id,
                }
                for fn in list(self.listeners):
                    fn(msg)
                if tr.status not in ACTIVE:
                    self._last_seen.pop(tr_id, None)

    def reap(self) -> None:
        """A child that exited without finishing its row has failed (a crash, a kill)."""
        for tr_id, code in self._children.reap():
            self._end_row(
                tr_id, TrainingStatus.FAILED, f"the training process exited with code {code}"
            )

    def close(self) -> None:
        self._children.close()


def artifact_from_blob(blob: bytes) -> Any:
    from models.artifact import load

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "model.npz"
        path.write_bytes(blob)
        return load(path)
