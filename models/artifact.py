"""Model artifacts without pickle: an `.npz` of arrays plus JSON metadata and a digest.

The digest (SHA-256 over the arrays and the metadata) makes a tampered or truncated file a clear
error; a file of another format version is refused by name.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from models.errors import ArtifactError
from models.features import FeatureSet
from models.mlp import ForceModel, MinMax, MLPWeights

FORMAT_VERSION = 1
_ARRAYS = ("w1", "b1", "w2", "b2", "w3", "b3", "x_lo", "x_hi", "y_lo", "y_hi")


@dataclass
class ModelArtifact:
    model: ForceModel
    features: FeatureSet
    feature_names: list[str]
    surfaces: list[str]
    rate_hz: float
    settings: dict[str, Any]
    metrics: dict[str, Any]
    lineage: list[str]  # the runs that trained it
    controller: dict[str, Any]  # admittance parameters it was trained under
    payload_flange_kg: float
    geometry: dict[str, Any]  # first contact point, circle centre, radius, direction (workpiece)
    input_range: tuple[list[float], list[float]]  # per feature, training min and max
    output_range: tuple[list[float], list[float]]  # per axis of F_h
    alpha: float  # 95th percentile of ∂F̂_h,n/∂F_env,n over training contact samples
    beta: float  # 95th percentile of ∂F̂_h,t/∂v_t
    extra: dict[str, Any] = field(default_factory=dict)

    def metadata(self) -> dict[str, Any]:
        return {
            "format_version": FORMAT_VERSION,
            "features": self.features.value,
            "feature_names": self.feature_names,
            "surfaces": self.surfaces,
            "rate_hz": self.rate_hz,
            "settings": self.settings,
            "metrics": self.metrics,
            "lineage": self.lineage,
            "controller": self.controller,
            "payload_flange_kg": self.payload_flange_kg,
            "geometry": self.geometry,
            "input_range": [list(self.input_range[0]), list(self.input_range[1])],
            "output_range": [list(self.output_range[0]), list(self.output_range[1])],
            "alpha": self.alpha,
            "beta": self.beta,
            "extra": self.extra,
        }


def _arrays(model: ForceModel) -> dict[str, np.ndarray]:
    w = model.weights
    return {
        **w.arrays(),
        "x_lo": model.x_scale.lo,
        "x_hi": model.x_scale.hi,
        "y_lo": model.y_scale.lo,
        "y_hi": model.y_scale.hi,
    }


def _digest(arrays: dict[str, np.ndarray], meta_json: str) -> str:
    h = hashlib.sha256()
    for name in _ARRAYS:
        a = np.ascontiguousarray(arrays[name], dtype=np.float64)
        h.update(name.encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    h.update(meta_json.encode())
    return h.hexdigest()


def save(artifact: ModelArtifact, path: str | Path) -> Path:
    path = Path(path)
    if path.suffix != ".npz":
        raise ArtifactError(f"a model file ends in .npz, got {path.name!r}")
    arrays = {k: np.asarray(v, dtype=np.float64) for k, v in _arrays(artifact.model).items()}
    meta_json = json.dumps(artifact.metadata(), sort_keys=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload: dict[str, np.ndarray] = {
        **arrays,
        "meta": np.array(meta_json),
        "digest": np.array(_digest(arrays, meta_json)),
    }
    with path.open("wb") as fh:
        np.savez(fh, **payload)  # type: ignore[arg-type]
    return path


def load(path: str | Path) -> ModelArtifact:
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: np.array(z[k], dtype=np.float64) for k in _ARRAYS}
            meta_json = str(z["meta"])
            digest = str(z["digest"])
    except FileNotFoundError:
        raise ArtifactError(f"no model file at {path}") from None
    except (KeyError, ValueError, OSError) as exc:
        raise ArtifactError(f"{path.name} is not a polishcell model file: {exc}") from None
    try:
        meta = json.loads(meta_json)
    except json.JSONDecodeError as exc:
        raise ArtifactError(f"{path.name}: metadata is not JSON ({exc})") from None
    version = meta.get("format_version")
    if version != FORMAT_VERSION:
        raise ArtifactError(
            f"{path.name} is model format version {version!r}; this polishcell reads version "
            f"{FORMAT_VERSION}"
        )
    if _digest(arrays, meta_json) != digest:
        raise ArtifactError(f"{path.name} was modified after it was saved (digest mismatch)")
    weights = MLPWeights(*(arrays[k] for k in ("w1", "b1", "w2", "b2", "w3", "b3")))
    model = ForceModel(
        weights, MinMax(arrays["x_lo"], arrays["x_hi"]), MinMax(arrays["y_lo"], arrays["y_hi"])
    )
    return ModelArtifact(
        model=model,
        features=FeatureSet(meta["features"]),
        feature_names=list(meta["feature_names"]),
        surfaces=list(meta["surfaces"]),
        rate_hz=float(meta["rate_hz"]),
        settings=dict(meta["settings"]),
        metrics=dict(meta["metrics"]),
        lineage=list(meta["lineage"]),
        controller=dict(meta["controller"]),
        payload_flange_kg=float(meta["payload_flange_kg"]),
        geometry=dict(meta["geometry"]),
        input_range=(list(meta["input_range"][0]), list(meta["input_range"][1])),
        output_range=(list(meta["output_range"][0]), list(meta["output_range"][1])),
        alpha=float(meta["alpha"]),
        beta=float(meta["beta"]),
        extra=dict(meta.get("extra", {})),
    )
