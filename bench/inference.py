"""`polishcell bench inference`: the cost of F̂_h for one sample (the control loop's call)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from models.mlp import ForceModel, MinMax, init_weights


def _per_call_us(fn: Any, x: Any, n: int = 20000) -> float:
    for _ in range(200):
        fn(x)
    t0 = time.perf_counter()
    for _ in range(n):
        fn(x)
    return (time.perf_counter() - t0) / n * 1e6


def run() -> dict[str, Any]:
    import torch

    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    w = init_weights(10, rng)
    model = ForceModel(w, MinMax(np.zeros(10), np.ones(10)), MinMax(np.zeros(3), np.ones(3)))
    x = rng.uniform(0, 1, 10)
    ours = _per_call_us(model.predict_one, x)
    net = torch.nn.Sequential(
        torch.nn.Linear(10, 40), torch.nn.ReLU(), torch.nn.Linear(40, 30), torch.nn.ReLU(),
        torch.nn.Linear(30, 3),
    ).double()  # fmt: skip
    with torch.no_grad():
        layers = [m for m in net if isinstance(m, torch.nn.Linear)]
        for layer, (wi, bi) in zip(layers, ((w.w1, w.b1), (w.w2, w.b2), (w.w3, w.b3)), strict=True):
            layer.weight.copy_(torch.from_numpy(wi.T))
            layer.bias.copy_(torch.from_numpy(bi))
    xt = torch.from_numpy(x)[None, :]
    with torch.inference_mode():
        eager = _per_call_us(net, xt)
        out = net.forward(xt)
        diff = float(np.max(np.abs(out.numpy()[0] - model.predict_one(x))))
    text = "\n".join(
        [
            "MLP 10-40-30-3, one sample per call",
            f"numpy (polishcell, scalers folded in): {ours:.1f} us/call   (target <= 10 us)",
            f"torch eager, inference_mode:           {eager:.1f} us/call",
            f"max |numpy - torch|: {diff:.2e} N",
        ]
    )
    return {"numpy_us": ours, "torch_eager_us": eager, "max_abs_diff": diff, "text": text}
