"""`polishcell bench train`: leave-one-trial-out CV of 6 trials, 200 epochs a fold, ours against a
plain sequential torch loop on the same amount of data.

The data are 6 synthetic trials of 3,900 samples (the size of a 5-cycle demonstration at 125 Hz)
with 10 inputs; the cost of SGD does not depend on what the numbers are. The plain torch loop is
timed for a few epochs of one fold and scaled to 200 epochs × 6 folds (printed as such).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from models.cv import folds
from models.train import TrainJob, TrainSettings, train_many

N_TRIALS, N_SAMPLES, N_IN = 6, 3900, 10


def _data(rng: np.random.Generator) -> list[tuple[np.ndarray, np.ndarray]]:
    out = []
    for _ in range(N_TRIALS):
        x = rng.normal(size=(N_SAMPLES, N_IN))
        y = np.stack([np.sin(x[:, 0]) + x[:, 1], x[:, 2] * x[:, 3], -10 + x[:, 4]], axis=1)
        out.append((x, y + 0.1 * rng.normal(size=y.shape)))
    return out


def _jobs(data: list[tuple[np.ndarray, np.ndarray]]) -> list[TrainJob]:
    jobs = []
    for f in folds(len(data)):
        jobs.append(
            TrainJob(
                x_train=np.concatenate([data[i][0] for i in f.train]),
                y_train=np.concatenate([data[i][1] for i in f.train]),
                x_val=data[f.val][0],
                y_val=data[f.val][1],
            )
        )
    return jobs


def _plain_torch_epoch_s(job: TrainJob, epochs: int) -> float:
    import torch

    torch.set_num_threads(1)
    torch.manual_seed(0)
    net = torch.nn.Sequential(
        torch.nn.Linear(N_IN, 40), torch.nn.ReLU(), torch.nn.Linear(40, 30), torch.nn.ReLU(),
        torch.nn.Linear(30, 3),
    )  # fmt: skip
    opt = torch.optim.SGD(net.parameters(), lr=0.05)
    x = torch.tensor(job.x_train, dtype=torch.float32)
    y = torch.tensor(job.y_train, dtype=torch.float32)
    lo, hi = x.min(0).values, x.max(0).values
    x = (x - lo) / (hi - lo)
    t0 = time.perf_counter()
    for _ in range(epochs):
        perm = torch.randperm(len(x))
        for s in range(0, len(x), 32):
            idx = perm[s : s + 32]
            opt.zero_grad()
            loss = torch.nn.functional.mse_loss(net(x[idx]), y[idx])
            loss.backward()
            opt.step()
    return (time.perf_counter() - t0) / epochs


def run(plain_epochs: int = 3) -> dict[str, Any]:
    data = _data(np.random.default_rng(0))
    jobs = _jobs(data)
    settings = TrainSettings()
    t0 = time.perf_counter()
    train_many(jobs, settings)
    ours = time.perf_counter() - t0
    per_epoch = _plain_torch_epoch_s(jobs[0], plain_epochs)
    plain = per_epoch * settings.epochs * len(jobs)
    text = "\n".join(
        [
            f"leave-one-trial-out CV: {N_TRIALS} folds x {settings.epochs} epochs, batch "
            f"{settings.batch_size}, {N_SAMPLES} samples a trial",
            f"ours (folds batched, numpy float32): {ours:.1f} s   (target <= 10 s)",
            f"plain sequential torch loop: {per_epoch * 1e3:.0f} ms/epoch measured over "
            f"{plain_epochs} epochs -> {plain:.0f} s for the same CV (scaled)",
        ]
    )
    return {"ours_s": ours, "plain_torch_s_scaled": plain, "plain_epoch_s": per_epoch, "text": text}
