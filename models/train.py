"""Training the MLP: MSE, plain SGD, mini-batches, early stopping on a whole validation trial.

Several networks (e.g. the folds of a cross-validation) train together as one batched model: the
same number of SGD steps per epoch for each, their weights stacked (K, in, out), so one step is a
handful of batched matrix products instead of K separate Python loops. A fold with fewer training
samples than the largest tops up each epoch's permutation with a few of its own samples drawn again.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from models.errors import DataError
from models.mlp import ForceModel, MinMax, MLPWeights, init_weights


class TrainSettings(BaseModel):
    """Hyper-parameters, with the thesis's values as defaults."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    epochs: int = Field(default=200, ge=1, le=10000)
    batch_size: int = Field(default=32, ge=1, le=4096)
    learning_rate: float = Field(default=0.05, gt=0.0, le=10.0)
    seed: int = 0
    workers: int = Field(
        default=1, ge=1, le=64, description="processes (measured: one batched process is fastest)"
    )


@dataclass(frozen=True)
class TrainJob:
    """One network to train: scaled-by-itself data, raw physical units in and out."""

    x_train: np.ndarray
    y_train: np.ndarray
    x_val: np.ndarray
    y_val: np.ndarray


@dataclass(frozen=True)
class Trained:
    model: ForceModel
    best_epoch: int
    val_mse_scaled: float
    train_loss: list[float]
    val_loss: list[float]


Progress = Callable[[int, int, np.ndarray, np.ndarray], None]  # epoch, epochs, train, val losses


def train_many(
    jobs: list[TrainJob],
    settings: TrainSettings,
    progress: Progress | None = None,
    workers: int | None = None,
) -> list[Trained]:
    """Train one network per job, deterministically for a given seed.

    Jobs are batched together; with `workers` > 1 they are split across processes (each job's
    random stream depends only on the seed and its index, so the split does not change results).
    """
    if not jobs:
        raise DataError("nothing to train")
    n_in = jobs[0].x_train.shape[1]
    for j in jobs:
        if j.x_train.shape[1] != n_in or len(j.x_train) < settings.batch_size or not len(j.x_val):
            raise DataError(
                f"each job needs ≥ {settings.batch_size} training samples with {n_in} inputs and "
                f"a validation set; got {j.x_train.shape} and {j.x_val.shape}"
            )
    if workers is None:
        workers = settings.workers
    workers = max(1, min(workers, len(jobs), os.cpu_count() or 1))
    indices = list(range(len(jobs)))
    if workers == 1:
        return _train_batch(jobs, indices, settings, progress)
    groups = [indices[w::workers] for w in range(workers)]
    ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context()
    with ctx.Pool(workers - 1) as pool:
        pending = [
            pool.apply_async(_train_batch, ([jobs[i] for i in g], g, settings, None))
            for g in groups[1:]
        ]
        first = _train_batch([jobs[i] for i in groups[0]], groups[0], settings, progress)
        rest = [p.get() for p in pending]
    out: list[Trained | None] = [None] * len(jobs)
    for g, res in zip(groups, [first, *rest], strict=True):
        for i, tr in zip(g, res, strict=True):
            out[i] = tr
    return [t for t in out if t is not None]


def _train_batch(
    jobs: list[TrainJob],
    indices: list[int],
    settings: TrainSettings,
    progress: Progress | None,
) -> list[Trained]:
    k = len(jobs)
    n_in = jobs[0].x_train.shape[1]
    rngs = [np.random.default_rng([settings.seed, i]) for i in indices]
    x_scales = [MinMax.fit(j.x_train) for j in jobs]
    y_scales = [MinMax.fit(j.y_train) for j in jobs]
    f = np.float32
    xs = [xsc.forward(j.x_train).astype(f) for xsc, j in zip(x_scales, jobs, strict=True)]
    ys = [ysc.forward(j.y_train).astype(f) for ysc, j in zip(y_scales, jobs, strict=True)]
    xv = [xsc.forward(j.x_val) for xsc, j in zip(x_scales, jobs, strict=True)]
    yv = [ysc.forward(j.y_val) for ysc, j in zip(y_scales, jobs, strict=True)]
    xv_aug = [np.hstack([v, np.ones((len(v), 1))]).astype(f) for v in xv]
    yv32 = [v.astype(f) for v in yv]
    inits = [init_weights(n_in, r) for r in rngs]
    h1n, h2n = inits[0].w1.shape[1], inits[0].w2.shape[1]
    # Augmented weights: the last row is the bias, activations carry a trailing column of ones.
    w1 = np.stack([np.vstack([w.w1, w.b1]) for w in inits]).astype(f)  # (k, in+1, 40)
    w2 = np.stack([np.vstack([w.w2, w.b2]) for w in inits]).astype(f)  # (k, 41, 30)
    w3 = np.stack([np.vstack([w.w3, w.b3]) for w in inits]).astype(f)  # (k, 31, 3)
    bs = settings.batch_size
    n_max = max(len(x) for x in xs)
    steps = -(-n_max // bs)
    total = steps * bs
    step_scale = f(2.0 / (bs * 3) * settings.learning_rate)  # lr · d(MSE)/d(output)
    best = [np.inf] * k
    best_w: list[MLPWeights | None] = [None] * k
    best_epoch = [0] * k
    hist_train: list[list[float]] = [[] for _ in range(k)]
    hist_val: list[list[float]] = [[] for _ in range(k)]
    xb_all = np.ones((k, total, n_in + 1), dtype=f)
    yb_all = np.empty((k, total, 3), dtype=f)
    a1 = np.ones((k, bs, h1n + 1), dtype=f)
    a2 = np.ones((k, bs, h2n + 1), dtype=f)
    h1 = np.empty((k, bs, h1n), dtype=f)
    h2 = np.empty((k, bs, h2n), dtype=f)
    err = np.empty((k, bs, 3), dtype=f)
    d2 = np.empty((k, bs, h2n), dtype=f)
    d1 = np.empty((k, bs, h1n), dtype=f)
    m1 = np.empty((k, bs, h1n), dtype=bool)
    m2 = np.empty((k, bs, h2n), dtype=bool)
    g1 = np.empty_like(w1)
    g2 = np.empty_like(w2)
    g3 = np.empty_like(w3)
    w3t = w3[:, :h2n, :].transpose(0, 2, 1)  # views: follow the updates in place
    w2t = w2[:, :h1n, :].transpose(0, 2, 1)
    for epoch in range(settings.epochs):
        for i in range(k):
            n = len(xs[i])
            perm = rngs[i].permutation(n)
            if n < total:
                perm = np.concatenate([perm, rngs[i].integers(0, n, total - n)])
            xb_all[i, :, :n_in] = xs[i][perm[:total]]
            yb_all[i] = ys[i][perm[:total]]
        loss_sum = np.zeros(k)
        tail = max(steps - 32, 0)  # the training loss is estimated over the epoch's last batches
        for s in range(steps):
            xb = xb_all[:, s * bs : (s + 1) * bs]
            np.matmul(xb, w1, out=h1)
            np.maximum(h1, 0.0, out=a1[:, :, :h1n])
            np.matmul(a1, w2, out=h2)
            np.maximum(h2, 0.0, out=a2[:, :, :h2n])
            np.matmul(a2, w3, out=err)
            err -= yb_all[:, s * bs : (s + 1) * bs]
            if s >= tail:
                loss_sum += np.einsum("kbo,kbo->k", err, err)
            err *= step_scale
            np.matmul(err, w3t, out=d2)
            np.greater(h2, 0.0, out=m2)
            d2 *= m2
            np.matmul(d2, w2t, out=d1)
            np.greater(h1, 0.0, out=m1)
            d1 *= m1
            np.matmul(a2.transpose(0, 2, 1), err, out=g3)
            w3 -= g3
            np.matmul(a1.transpose(0, 2, 1), d2, out=g2)
            w2 -= g2
            np.matmul(xb.transpose(0, 2, 1), d1, out=g1)
            w1 -= g1
        train_mse = loss_sum / ((steps - tail) * bs * 3)
        for i in range(k):
            # Validation in float32 on the augmented weights; a copy is made only for a new best.
            hv = np.maximum(xv_aug[i] @ w1[i], 0.0)
            hv = np.maximum(hv @ w2[i, :-1] + w2[i, -1], 0.0)
            e = hv @ w3[i, :-1] + w3[i, -1] - yv32[i]
            val = float(np.mean(e * e))
            hist_train[i].append(float(train_mse[i]))
            hist_val[i].append(val)
            if val < best[i]:
                best[i] = val
                best_epoch[i] = epoch + 1
                best_w[i] = _unaugment(w1[i], w2[i], w3[i])
        if progress is not None:
            progress(epoch + 1, settings.epochs, train_mse, np.asarray([h[-1] for h in hist_val]))
    out = []
    for i in range(k):
        w = best_w[i]
        assert w is not None  # at least one epoch ran
        out.append(
            Trained(
                ForceModel(w, x_scales[i], y_scales[i]),
                best_epoch[i],
                best[i],
                hist_train[i],
                hist_val[i],
            )
        )
    return out


def _unaugment(w1: np.ndarray, w2: np.ndarray, w3: np.ndarray) -> MLPWeights:
    return MLPWeights(
        w1[:-1].astype(float), w1[-1].astype(float),
        w2[:-1].astype(float), w2[-1].astype(float),
        w3[:-1].astype(float), w3[-1].astype(float),
    )  # fmt: skip
