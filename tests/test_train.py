"""Trainer: rollout gradients, the time-series split, and learning on twin data."""

import numpy as np
import pytest
from helpers import random_model

from nlsoft_min import data
from nlsoft_min.errors import InputError
from nlsoft_min.model import RecursiveModel
from nlsoft_min.train import (
    Adam,
    TrainConfig,
    evaluate_windows,
    fit,
    fold_blocks,
    rollout_loss,
    rollout_starts,
    train,
)


def _problem(arch, K, seed=0, carry=False):
    rng = np.random.default_rng(seed)
    model = random_model(arch, rng, seed, y_scale_mm=(0.5, 2.0), carry_state=carry)
    rows = 12
    X = rng.normal(size=(rows, model.p))
    Y = rng.normal(size=(rows, 3))
    starts = np.array([0, 2, 5])
    return model, X, Y, starts


@pytest.mark.parametrize("arch,carry", [("fc", False), ("gru", False), ("lstm", False),
                                        ("gru", True), ("lstm", True)])
def test_rollout_gradient_matches_central_differences(arch, carry):
    """Back-propagation through the fed-back predictions (alpha) and, if carried, states."""
    K = 4
    model, X, Y, starts = _problem(arch, K, seed=5, carry=carry)
    _, _, grads = rollout_loss(model, X, Y, starts, K, grads=True)
    eps, worst = 1e-6, 0.0
    for i, name, arr in model.param_arrays():
        numeric = np.zeros_like(arr)
        flat, nflat = arr.reshape(-1), numeric.reshape(-1)
        for e in range(flat.size):
            keep = flat[e]
            flat[e] = keep + eps
            lp = rollout_loss(model, X, Y, starts, K)[0]
            flat[e] = keep - eps
            lm = rollout_loss(model, X, Y, starts, K)[0]
            flat[e] = keep
            nflat[e] = (lp - lm) / (2 * eps)
        a = grads[i][name]
        rel = np.max(np.abs(a - numeric)) / max(1e-8, np.max(np.abs(a)) + np.max(np.abs(numeric)))
        worst = max(worst, rel)
    assert worst <= 1e-6, f"{arch}: worst relative gradient error {worst:.2e}"


def test_rollout_feeds_back_predictions_and_holds_sensors():
    model, X, Y, starts = _problem("fc", 3, seed=1)
    _, y_hat, _ = rollout_loss(model, X, Y, starts, 3)
    # step 1 by hand: alpha slot 0 = step-0 prediction, slots 1, 2 from data; sensors of row r
    x = X[starts + 1].copy()
    x[:, 6:9] = y_hat[:, 0]
    x[:, 15:] = X[starts, 15:]
    assert np.max(np.abs(model.predict(x) - y_hat[:, 1])) < 1e-12
    # K = 1 is teacher forcing: plain predictions
    _, one, _ = rollout_loss(model, X, Y, starts, 1)
    assert np.max(np.abs(one[:, 0] - model.predict(X[starts]))) < 1e-12


def test_rollout_starts_stay_inside_episodes():
    t_index = np.array([3, 4, 5, 6, 10, 11, 12, 13, 14])
    assert rollout_starts(t_index, 3).tolist() == [0, 1, 4, 5, 6]
    assert rollout_starts(t_index, 1).tolist() == list(range(9))
    assert rollout_starts(t_index, 20).size == 0


def test_folds_expand_and_never_train_on_the_future():
    blocks = fold_blocks(110, 10)
    assert len(blocks) == 10
    for k, (tr, te) in enumerate(blocks):
        assert tr.max() < te.min()  # training strictly before the test block
        if k:
            assert len(tr) > len(blocks[k - 1][0])  # expanding window
    assert np.array_equal(np.concatenate([blocks[0][0]] + [te for _, te in blocks]),
                          np.arange(110))
    with pytest.raises(InputError):
        fold_blocks(110, 1)
    with pytest.raises(InputError):
        fold_blocks(15, 10)


def test_adam_minimises_a_quadratic():
    x = np.array([3.0, -2.0])
    opt = Adam([x], lr=0.1)
    for _ in range(500):
        opt.step([2 * (x - np.array([1.0, 0.5]))])
    assert np.max(np.abs(x - [1.0, 0.5])) < 1e-3


@pytest.fixture(scope="module")
def small_twin_data():
    return data.collect(3, seed=11)


@pytest.mark.xdist_group("train_module_fixtures")  # computed once
def test_training_learns_the_twin(small_twin_data):
    """A short run of both stages reaches sub-millimetre one-step error on held-out data."""
    X, Y, t_index = data.windows(small_twin_data, 2, 2)
    cfg = TrainConfig(epochs=10, rollout_fresh_steps=12, rollout_held_steps=5, rollout_epochs=2,
                       max_samples_per_epoch=20000)
    model = RecursiveModel("gru", seed=0)
    n_train = int(0.8 * len(X))
    fit(model, X[:n_train], Y[:n_train], t_index[:n_train], cfg)
    res = evaluate_windows(model, X[n_train:], Y[n_train:], t_index[n_train:])
    hold = np.mean(np.linalg.norm(X[n_train:, 4:7] - Y[n_train:], axis=1))  # y_hat = y_t
    assert res["hold_l2_mm"] == pytest.approx(hold)
    untrained = evaluate_windows(RecursiveModel("gru", seed=0), X[n_train:], Y[n_train:],
                                 t_index[n_train:])
    assert res["l2_mm"] < 0.6, res
    assert res["rollout_l2_mm"] < 0.1 * untrained["rollout_l2_mm"], (res, untrained)


@pytest.mark.xdist_group("train_module_fixtures")  # computed once
def test_train_report_has_the_promised_keys(small_twin_data):
    cfg = TrainConfig(epochs=2, rollout_fresh_steps=6, rollout_held_steps=3, rollout_epochs=1,
                       max_samples_per_epoch=5000)
    model, report = train("fc", small_twin_data, folds=2, cfg=cfg)
    for key in ("model", "n_params", "flash_bytes"):
        assert key in report
    assert report["model"] == "fc" and report["n_params"] == 243
    assert len(report["l2_mm"]["folds"]) == 2
    assert report["l2_mm"]["mean"] == pytest.approx(np.mean(report["l2_mm"]["folds"]))
    for key in ("rollout_l2_mm", "free_run_l2_mm", "hold_l2_mm"):
        assert len(report[key]["folds"]) == 2
    assert report["teacher_forced"]["l2_mm"]["mean"] > 0
    assert isinstance(report["rollout_training_lowers_rollout_l2"], bool)
    assert np.isfinite(model.predict(np.zeros((1, model.p)))).all()
