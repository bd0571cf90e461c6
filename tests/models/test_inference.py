import numpy as np
import pytest
import torch

from controller.reference import ReferenceInput
from models.artifact import FORMAT_VERSION, ModelArtifact, load, save
from models.errors import ArtifactError, DataError
from models.features import FeatureSet, feature_names
from models.loop_gain import alpha_beta, check_activation
from models.mlp import ForceModel, MinMax, init_weights
from models.source import LearnedSource
from models.train import TrainSettings
from tests.models.conftest import synthetic_trial


def _torch_net(model: ForceModel) -> torch.nn.Sequential:
    w = model.weights
    net = torch.nn.Sequential(
        torch.nn.Linear(w.w1.shape[0], 40), torch.nn.ReLU(), torch.nn.Linear(40, 30),
        torch.nn.ReLU(), torch.nn.Linear(30, 3),
    ).double()  # fmt: skip
    layers = [m for m in net if isinstance(m, torch.nn.Linear)]
    with torch.no_grad():
        for layer, (wi, bi) in zip(layers, ((w.w1, w.b1), (w.w2, w.b2), (w.w3, w.b3)), strict=True):
            layer.weight.copy_(torch.from_numpy(wi.T))
            layer.bias.copy_(torch.from_numpy(bi))
    return net


def test_numpy_forward_equals_torch_within_1e_6() -> None:
    rng = np.random.default_rng(0)
    lo, hi = rng.uniform(-5, 0, 10), rng.uniform(1, 5, 10)
    model = ForceModel(
        init_weights(10, rng), MinMax(lo, hi), MinMax(np.array([-5.0, -5, -30]), np.ones(3) * 5)
    )
    x = rng.uniform(-6, 6, (500, 10))
    net = _torch_net(model)
    with torch.no_grad():
        ref_scaled = net(torch.from_numpy(model.x_scale.forward(x))).numpy()
    ref = model.y_scale.inverse(ref_scaled)
    np.testing.assert_allclose(model.predict(x), ref, atol=1e-6)
    for i in range(20):
        np.testing.assert_allclose(model.predict_one(x[i]), ref[i], atol=1e-6)


@pytest.fixture(scope="module")
def trained_artifact() -> ModelArtifact:
    from models.learn import train_artifact

    rng = np.random.default_rng(3)
    trials = [synthetic_trial(f"r{i}", "whiteboard", rng, n=800, slope=0.6) for i in range(3)]
    metas = [
        {
            "first_contact_wp_m": [0.1, 0.0, 0.0],
            "circle_center_wp_m": [0.0, 0.0, 0.0],
            "circle_radius_m": 0.1,
            "admittance": {"mass_kg": [3, 3, 10], "damping_n_s_per_m": [30, 30, 400]},
            "payload_flange_kg": 1.9,
        }
    ] * 3
    return train_artifact(trials, metas, FeatureSet.THESIS, TrainSettings(epochs=60))


def test_alpha_and_beta_of_a_model_with_a_known_slope() -> None:
    # Hand-set weights: F̂_h,z = k · F_env,z while pressing, F̂_h,x = c · v_x while moving +x.
    k, c = 0.7, 12.0
    w = init_weights(10, np.random.default_rng(0))
    w1 = np.zeros_like(w.w1)
    w1[8, 0] = -1.0  # hidden 0 = relu(−F_env,z) = F_env,n
    w1[3, 1] = 1.0  # hidden 1 = relu(v_x)
    w2 = np.zeros_like(w.w2)
    w2[0, 0] = w2[1, 1] = 1.0
    w3 = np.zeros_like(w.w3)
    w3[0, 2] = -k
    w3[1, 0] = c
    weights = type(w)(w1, np.zeros(40), w2, np.zeros(30), w3, np.zeros(3))
    model = ForceModel(weights, MinMax(np.zeros(10), np.ones(10)), MinMax(np.zeros(3), np.ones(3)))
    rng = np.random.default_rng(1)
    x = np.zeros((200, 10))
    x[:, 3] = rng.uniform(0.02, 0.2, 200)
    x[:, 8] = -rng.uniform(2.0, 20.0, 200)
    np.testing.assert_allclose(model.predict(x)[:, 2], k * x[:, 8])
    a, b = alpha_beta(model.jacobian(x), x, FeatureSet.THESIS)
    assert a == pytest.approx(k, abs=1e-12)
    assert b == pytest.approx(c, abs=1e-12)


def test_alpha_beta_on_an_exact_linear_jacobian() -> None:
    n = 50
    x = np.zeros((n, 10))
    x[:, 3] = 0.1  # moving along +x
    x[:, 8] = -10.0
    x[:, 9] = 0.5
    jac = np.zeros((n, 3, 10))
    jac[:, 2, 8] = 0.7  # ∂F_h,z/∂F_env,z
    jac[:, 0, 3] = 12.0  # ∂F_h,x/∂v_x
    a, b = alpha_beta(jac, x, FeatureSet.THESIS)
    assert a == pytest.approx(0.7) and b == pytest.approx(12.0)
    jac[:, 2, 9] = -2.0  # through μ = |F_t|/F_n: ∂F_h,n/∂F_n gains (−∂F_h,z/∂μ)(−μ/F_n)
    a, _ = alpha_beta(jac, x, FeatureSet.THESIS)
    assert a == pytest.approx(0.7 - 2.0 * 0.5 / 10.0)
    assert alpha_beta(jac, x, FeatureSet.NOCOPY)[0] == 0.0
    # Through the depth: F̂_h,z = 5000·rel_z on a 2·10⁴ N/m surface adds 5000 / 2e4 = 0.25.
    jac[:, 2, 9] = 0.0
    jac[:, 2, 2] = 5000.0
    a, _ = alpha_beta(jac, x, FeatureSet.THESIS, stiffness_n_per_m=np.full(n, 2e4))
    assert a == pytest.approx(0.7 + 0.25)
    a, _ = alpha_beta(jac, x, FeatureSet.THESIS, stiffness_n_per_m=np.full(n, np.inf))
    assert a == pytest.approx(0.7)


def test_activation_warns_and_refuses_as_stated() -> None:
    ctrl = {"mass_kg": [3, 3, 10], "damping_n_s_per_m": [30, 30, 400]}
    ok = dict(trained_controller=ctrl, trained_payload_kg=1.9, controller=ctrl, payload_kg=1.9)
    assert check_activation(alpha=0.3, beta=5.0, **ok).allowed
    warn = check_activation(alpha=0.6, beta=5.0, **ok)
    assert warn.allowed and "α = 0.60 > 0.5" in warn.warnings[0]
    bad = check_activation(alpha=0.92, beta=5.0, **ok)
    assert not bad.allowed and "copies the reaction" in bad.reason
    bad = check_activation(alpha=0.1, beta=24.0, **ok)  # 0.8 × b_t = 24
    assert not bad.allowed and "cancel the admittance damping" in bad.reason
    other = {"mass_kg": [3, 3, 10], "damping_n_s_per_m": [30, 30, 800]}
    bad = check_activation(alpha=0.1, beta=1.0, **{**ok, "controller": other})
    assert not bad.allowed and "trained under admittance" in bad.reason
    bad = check_activation(alpha=0.1, beta=1.0, **{**ok, "payload_kg": 2.5})
    assert not bad.allowed and "payload" in bad.reason


def test_artifact_round_trip_and_clear_errors(tmp_path, trained_artifact) -> None:
    path = save(trained_artifact, tmp_path / "m.npz")
    back = load(path)
    x = np.random.default_rng(0).uniform(-1, 1, (10, 10))
    np.testing.assert_array_equal(back.model.predict(x), trained_artifact.model.predict(x))
    assert back.metadata() == trained_artifact.metadata()
    assert back.lineage == ["r0", "r1", "r2"] and back.rate_hz == 125.0
    assert back.feature_names == feature_names(FeatureSet.THESIS)
    # Tampered weights.
    data = dict(np.load(path))
    data["w2"] = data["w2"] + 1e-3
    np.savez(tmp_path / "t.npz", **data)
    with pytest.raises(ArtifactError, match="modified after it was saved"):
        load(tmp_path / "t.npz")
    # Another format version.
    import json

    meta = json.loads(str(data["meta"]))
    meta["format_version"] = FORMAT_VERSION + 1
    data = dict(np.load(path))
    data["meta"] = np.array(json.dumps(meta, sort_keys=True))
    np.savez(tmp_path / "v.npz", **data)
    with pytest.raises(ArtifactError, match="format version 2"):
        load(tmp_path / "v.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a model")
    with pytest.raises(ArtifactError, match="not a polishcell model"):
        load(tmp_path / "junk.npz")
    with pytest.raises(ArtifactError, match="no model file"):
        load(tmp_path / "missing.npz")


def test_learned_source_clamps_to_the_training_range_and_flags_new_inputs(trained_artifact) -> None:
    src = LearnedSource(trained_artifact, "whiteboard")
    lo = np.asarray(trained_artifact.input_range[0])
    hi = np.asarray(trained_artifact.input_range[1])
    mid = (lo + hi) / 2
    inside = ReferenceInput(0.0, mid[0:3], mid[3:6], mid[6:9], float(mid[9]), 0.0)
    f = src.reference(inside)
    assert not src.out_of_range
    np.testing.assert_allclose(f, trained_artifact.model.predict_one(mid), atol=1e-9)
    far = ReferenceInput(0.0, mid[0:3], mid[3:6], np.array([0.0, 0.0, -500.0]), 0.1, 0.0)
    f = src.reference(far)
    assert src.out_of_range and "fenv_z" in src.last_flagged and src.out_of_range_ticks == 1
    out_lo, out_hi = trained_artifact.output_range
    assert np.all(f >= np.asarray(out_lo) - 1e-12) and np.all(f <= np.asarray(out_hi) + 1e-12)


def test_nocopy_source_needs_a_surface_it_knows() -> None:
    from models.learn import train_artifact

    rng = np.random.default_rng(4)
    trials = [synthetic_trial(f"q{i}", "whiteboard", rng, n=600) for i in range(3)]
    art = train_artifact(trials, [{}] * 3, FeatureSet.NOCOPY, TrainSettings(epochs=5))
    with pytest.raises(DataError, match="cannot polish 'glass'"):
        LearnedSource(art, "glass")
    assert art.alpha == 0.0


def test_the_plan_takes_the_models_circle_and_refuses_a_geometry_without_one(
    trained_artifact,
) -> None:
    import dataclasses

    from models.source import autonomous_plan

    origin = np.array([0.5, 0.1, 0.2])
    plan = autonomous_plan(trained_artifact, origin, cycles=2.0)
    np.testing.assert_allclose(plan.circle_center_m, origin)
    assert plan.radius_m == 0.1 and plan.direction == 1
    # the damper toward the mean speed yields to the learned speed profile along the circle
    assert plan.speed_gain_n_s_per_m == 30.0 and plan.speed_m_s == pytest.approx(
        trained_artifact.geometry["mean_speed_m_s"]
    )
    g = {k: v for k, v in trained_artifact.geometry.items() if k != "circle_radius_m"}
    no_radius = dataclasses.replace(trained_artifact, geometry=g)
    with pytest.raises(DataError, match="the model's geometry has no circle_radius_m"):
        autonomous_plan(no_radius, origin, cycles=2.0)


def test_nocopy_live_inputs_are_the_trained_ones_and_the_passes_stay_in_range() -> None:
    import dataclasses

    from models.features import trial_features
    from models.learn import train_artifact

    rng = np.random.default_rng(5)
    trials = [synthetic_trial(f"p{i}", "whiteboard", rng, n=900) for i in range(3)]
    art = train_artifact(trials, [{}] * 3, FeatureSet.NOCOPY, TrainSettings(epochs=5))
    assert "passes" in art.feature_names
    src = LearnedSource(art, "whiteboard")
    t = trials[0]
    x = trial_features(t, FeatureSet.NOCOPY, ("whiteboard",))
    zero = np.zeros(3)
    # Tick by tick the live inputs give what the model gives on the trial's own rows.
    for i in range(0, len(t), 97):
        live = ReferenceInput(0.0, t.pos_rel_m[i], zero, zero, 0.0, float(t.phase_rad[i]))
        np.testing.assert_allclose(
            src.reference(live), np.clip(art.model.predict_one(x[i]), *art.output_range), atol=1e-9
        )
    # Past the passes it was shown it goes on as in the last: the count is held at the range's top.
    k = art.feature_names.index("passes")
    top = art.input_range[1][k]
    far_on = ReferenceInput(0.0, t.pos_rel_m[0], zero, zero, 0.0, 2 * np.pi * (top + 7.0))
    at_top = ReferenceInput(0.0, t.pos_rel_m[0], zero, zero, 0.0, 2 * np.pi * top)
    np.testing.assert_allclose(src.reference(far_on), src.reference(at_top), atol=1e-9)
    assert "passes" not in src.last_flagged
    # A model trained before the passes were a feature is fed its own four inputs and the surface.
    names = [n for n in art.feature_names if n != "passes"]
    old_w = dataclasses.replace(art.model.weights, w1=np.delete(art.model.weights.w1, k, axis=0))
    old_scale = MinMax(np.delete(art.model.x_scale.lo, k), np.delete(art.model.x_scale.hi, k))
    old_model = ForceModel(old_w, old_scale, art.model.y_scale)
    old = dataclasses.replace(
        art,
        model=old_model,
        feature_names=names,
        input_range=tuple(list(np.delete(np.asarray(r), k)) for r in art.input_range),
    )
    f = LearnedSource(old, "whiteboard").reference(
        ReferenceInput(0.0, t.pos_rel_m[3], zero, zero, 0.0, float(t.phase_rad[3]))
    )
    np.testing.assert_allclose(
        f, np.clip(old_model.predict_one(np.delete(x[3], k)), *art.output_range), atol=1e-9
    )
