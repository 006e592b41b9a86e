"""Training the child model h (paper, "Step 2: Learning the model").

Mini-batch Adam on the per-axis weighted squared error of the authors' code
(weights AXIS_WEIGHTS on y0, y1, y2), early stopping on a held-out tail of the training
data, and the paper's 10-fold time-series split: expanding windows, each fold trained
on everything before its test block and never on the future, reporting the L2 error in
mm as mean +/- std over the folds.

The training problem is posed through one function, ``rollout_loss``:
- teacher forcing (K = 1): alpha holds measured past positions, as in the paper's
  offline error;
- K-step rollouts (K > 1): alpha is fed the model's own predictions, as the controller
  feeds it (docs/facts.md: "Judge models the way the controller uses them"). Gradients flow
  back through the fed-back predictions (back-propagation through the recursion). The
  sensors are either held at l_t over the K steps, as over the controller's horizon, or
  read afresh each step, as when the controller's estimate of y runs from sample to
  sample with no motion capture. The fine-tuning stage minimises the sum of both:
  J = J_fresh(K = rollout_fresh_steps) + J_held(K = rollout_held_steps).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np

from nlsoft_min.data import Dataset, windows
from nlsoft_min.errors import InputError
from nlsoft_min.model import ARCHITECTURES, M_INPUTS, N_OUTPUTS, RecursiveModel, fit_normalisation

AXIS_WEIGHTS = np.array([0.2, 0.4, 0.4])  # the authors' per-axis loss weights (docs/facts.md)
EVAL_HORIZON = 10  # K of the rollout error: 83 ms at 120 Hz, a controller-sized horizon


@dataclass
class TrainConfig:
    epochs: int = 40  # teacher-forced epochs (upper bound; early stopping ends sooner)
    batch: int = 256
    lr: float = 3e-3
    patience: int = 6  # epochs without a better validation loss before stopping
    val_fraction: float = 0.1  # held-out tail of the training data for early stopping
    # Rollout fine-tuning; both K = 0 switch it off. 60 samples = 0.5 s, long enough for
    # the estimate to drift if the model leans on alpha instead of the sensors.
    rollout_fresh_steps: int = 60  # K with sensors read afresh (the running estimate)
    rollout_held_steps: int = EVAL_HORIZON  # K with sensors held (the prediction horizon)
    rollout_epochs: int = 60
    rollout_lr: float = 1e-3
    max_samples_per_epoch: int = 240000  # step evaluations per epoch, for training and validation
    grad_clip: float = 5.0  # global gradient-norm clip, keeps rollout training stable
    seed: int = 0


class Adam:
    """Adam (Kingma & Ba) over a list of arrays, updated in place."""

    def __init__(self, params, lr, beta1=0.9, beta2=0.999, eps=1e-8):
        self.params, self.lr = params, lr
        self.beta1, self.beta2, self.eps = beta1, beta2, eps
        self.m = [np.zeros_like(p) for p in params]
        self.v = [np.zeros_like(p) for p in params]
        self.t = 0

    def step(self, grads):
        self.t += 1
        c1, c2 = 1.0 - self.beta1**self.t, 1.0 - self.beta2**self.t
        for p, g, m, v in zip(self.params, grads, self.m, self.v):
            m *= self.beta1
            m += (1.0 - self.beta1) * g
            v *= self.beta2
            v += (1.0 - self.beta2) * g * g
            p -= self.lr * (m / c1) / (np.sqrt(v / c2) + self.eps)


# ------------------------------------------------------------------------ rollouts
def rollout_starts(t_index, K: int) -> np.ndarray:
    """Rows r whose next K-1 windows are the consecutive samples of the same episode."""
    t_index = np.asarray(t_index)
    if len(t_index) < K:
        return np.zeros(0, dtype=int)
    ok = np.ones(len(t_index) - K + 1, dtype=bool)
    for j in range(1, K):
        ok &= t_index[j:len(t_index) - K + 1 + j] == t_index[:len(t_index) - K + 1] + j
    return np.nonzero(ok)[0]


def rollout_loss(model: RecursiveModel, X, Y, starts, K: int, held_sensors=True, grads=False):
    """K recursive calls of h from each start row; loss, predictions and optionally grads.

    Step j of a rollout from row r uses the measured commands tau of row r+j; alpha slot
    k (y_{t+j-k}) is the model's own prediction once j-k >= 1 and the measurement
    before; the sensors are those of row r when ``held_sensors`` (the controller holds
    l_t over its horizon), else row r+j's. Loss: mean over starts and steps of
    sum_a AXIS_WEIGHTS[a] (y_hat_a - y_a)^2 [mm^2]. Returns (loss, y_hat (S, K, n),
    grads as a list of per-layer dicts, or None).
    """
    m, n, nd, dd = M_INPUTS, N_OUTPUTS, model.n_d, model.d_d
    a0, l0 = nd * m, nd * m + dd * n  # first alpha and first sensor column
    S = len(starts)
    y_hat = np.zeros((S, K, n), model.dtype)
    caches, states = [], None
    for j in range(K):
        x = X[starts + j].astype(model.dtype)  # (S, p)
        for k in range(min(j, dd)):  # alpha slot k holds y_{t+j-k}, predicted at step j-k-1
            x[:, a0 + k * n: a0 + (k + 1) * n] = y_hat[:, j - k - 1]
        if held_sensors:
            x[:, l0:] = X[starts, l0:]
        out, new_states, cache = model.forward_normalised(
            model.normalise(x), states if model.carry_state else None, False)
        states = new_states
        y_hat[:, j] = model.y_offset + model.y_scale * out
        if grads:
            caches.append(cache)
    err = y_hat - Y[starts[:, None] + np.arange(K)[None, :]]  # (S, K, n)
    loss = float(np.mean(np.sum(AXIS_WEIGHTS * err * err, axis=2)))
    if not grads:
        return loss, y_hat, None
    d_yhat = 2.0 * AXIS_WEIGHTS * err / (S * K)  # (S, K, n) dLoss/dy_hat
    total = None
    d_states = None
    for j in range(K - 1, -1, -1):
        d_out = d_yhat[:, j] * model.y_scale  # (S, n)
        dx_n, d_prev, g = model.backward_normalised(d_out, caches[j],
                                                    d_states if model.carry_state else None)
        d_states = d_prev
        dx = dx_n / model.x_scale  # (S, p) raw-input gradient
        for k in range(min(j, dd)):
            d_yhat[:, j - k - 1] += dx[:, a0 + k * n: a0 + (k + 1) * n]
        total = _add_grads(total, g)
    return loss, y_hat, total


def _add_grads(a, b):
    """Sum of two per-layer gradient lists; None counts as zero."""
    if a is None:
        return b
    return [{key: x[key] + y[key] for key in x} for x, y in zip(a, b)]


def _objective(model, X, Y, starts, terms, grads=False):
    """Sum of rollout_loss over terms [(K, held_sensors), ...] from the same starts."""
    total, total_g = 0.0, None
    for K, held in terms:
        loss, _, g = rollout_loss(model, X, Y, starts, K, held, grads)
        total += loss
        if grads:
            total_g = _add_grads(total_g, g)
    return total, total_g


def _run_epochs(model, X, Y, tr_idx, va_idx, terms, epochs, lr, cfg, rng, log, label):
    """Adam epochs on the rollout terms, early stopping on the held-out rows; keeps the best."""
    K = max(k for k, _ in terms)
    train_starts, val_starts = _rollout_rows(tr_idx, va_idx, K)
    per_epoch = max(1, min(len(train_starts), cfg.max_samples_per_epoch // K))
    if len(val_starts) > per_epoch:  # evenly spaced, so every epoch is judged on the same rows
        val_starts = val_starts[np.linspace(0, len(val_starts) - 1, per_epoch).astype(int)]
    arrays = [arr for _, _, arr in model.param_arrays()]
    opt = Adam(arrays, lr)
    best_loss, best, stale = np.inf, [a.copy() for a in arrays], 0
    for epoch in range(epochs):
        order = rng.permutation(train_starts)[:per_epoch]
        train_loss = 0.0
        for b in range(0, len(order), cfg.batch):
            batch = order[b:b + cfg.batch]
            loss, g = _objective(model, X, Y, batch, terms, grads=True)
            flat = [g[i][name] for i, name, _ in model.param_arrays()]
            norm = np.sqrt(sum(float(np.sum(x * x)) for x in flat))
            if norm > cfg.grad_clip:
                flat = [x * (cfg.grad_clip / norm) for x in flat]
            opt.step(flat)
            train_loss += loss * len(batch)
        val_loss = _objective(model, X, Y, val_starts, terms)[0]
        if log:
            log(f"{label} epoch {epoch + 1}/{epochs}: train {train_loss / len(order):.4f} "
                f"val {val_loss:.4f} mm^2")
        if val_loss < best_loss - 1e-9:
            best_loss, best, stale = val_loss, [a.copy() for a in arrays], 0
        else:
            stale += 1
            if stale >= cfg.patience:
                break
    for arr, saved in zip(arrays, best):
        arr[...] = saved
    return best_loss


def _rollout_rows(tr_idx, va_idx, K: int):
    """Start rows of the K-step rollouts in the training rows and in the held-out tail
    (as rows of tr_idx + va_idx); InputError if either has none."""
    train_starts = rollout_starts(tr_idx, K)
    val_starts = len(tr_idx) + rollout_starts(va_idx, K)  # rows of the held-out tail
    if len(train_starts) == 0 or len(val_starts) == 0:
        raise InputError(f"too little data for {K}-step rollouts: use more data or a smaller "
                         "--rollout-fresh-steps / --rollout-held-steps")
    return train_starts, val_starts


def _split(t_index, val_fraction):
    """Training rows and the held-out tail (in time order) used for early stopping."""
    n_val = max(1, int(len(t_index) * val_fraction))
    return t_index[:-n_val], t_index[-n_val:]


def rollout_terms(cfg: TrainConfig):
    """The fine-tuning objective's terms [(K, held_sensors)]; empty when switched off."""
    return [(k, held) for k, held in ((cfg.rollout_fresh_steps, False),
                                      (cfg.rollout_held_steps, True)) if k > 1]


def fit(model: RecursiveModel, X, Y, t_index, cfg: TrainConfig, log=None, label="train"):
    """Train on windows (X, Y): teacher forcing, then rollout fine-tuning.

    The last ``val_fraction`` of the rows (in time order) is held out for early
    stopping. Normalisation constants come from the training rows.
    """
    rng = np.random.default_rng(cfg.seed)
    tr_idx, va_idx = _split(t_index, cfg.val_fraction)
    fit_normalisation(model, X[:len(tr_idx)], Y[:len(tr_idx)])
    _run_epochs(model, X, Y, tr_idx, va_idx, [(1, True)], cfg.epochs, cfg.lr, cfg, rng, log,
                f"{label} one-step")
    fine_tune(model, X, Y, t_index, cfg, log, label)
    return model


def fine_tune(model: RecursiveModel, X, Y, t_index, cfg: TrainConfig, log=None, label="train"):
    """The rollout stage: alpha from the model's own predictions, sensors fresh and held."""
    terms = rollout_terms(cfg)
    if terms:
        rng = np.random.default_rng(cfg.seed + 1)
        tr_idx, va_idx = _split(t_index, cfg.val_fraction)
        name = " + ".join(f"K={k} {'held' if held else 'fresh'}" for k, held in terms)
        _run_epochs(model, X, Y, tr_idx, va_idx, terms, cfg.rollout_epochs, cfg.rollout_lr,
                    cfg, rng, log, f"{label} rollout {name}")
    return model


# ------------------------------------------------------------------------ evaluation
def evaluate(model: RecursiveModel, dataset: Dataset, horizon: int = EVAL_HORIZON) -> dict:
    """Errors [mm] of ``model`` on ``dataset``, the way the paper and the controller see it.

    l2_mm: one step, alpha from measurements (the paper's offline L2 error);
    rollout_l2_mm: mean over ``horizon`` recursive steps with held sensors, started at
    every window (the controller's prediction horizon); and both for the persistence
    baseline (hold_l2_mm, hold_rollout_l2_mm); free_run_l2_mm: see ``free_run_l2``.
    """
    X, Y, t_index = windows(dataset, model.n_d, model.d_d)
    if len(X) == 0:
        raise InputError(f"{len(dataset)} samples hold no model input window (n_d = "
                         f"{model.n_d}, d_d = {model.d_d} consecutive samples and the next "
                         "one, in one episode)")
    return evaluate_windows(model, X, Y, t_index, horizon)


def evaluate_windows(model, X, Y, t_index, horizon=EVAL_HORIZON):
    """``evaluate`` on windows, with the persistence baseline y_hat_{t+j} = y_t beside it.

    The baseline tells what an error means: at 120 Hz the end effector moves little in
    one sample, so holding the last measured position is already close in one step.
    """
    a0 = model.n_d * M_INPUTS
    y_t = X[:, a0:a0 + N_OUTPUTS]  # (M, n) the newest measured position in alpha
    out = {"l2_mm": l2(model.predict(X), Y), "hold_l2_mm": l2(y_t, Y), "samples": int(len(X))}
    starts = rollout_starts(t_index, horizon)
    if len(starts):
        _, y_hat, _ = rollout_loss(model, X, Y, starts, horizon)
        target = Y[starts[:, None] + np.arange(horizon)[None, :]].reshape(-1, N_OUTPUTS)
        held = np.repeat(y_t[starts], horizon, axis=0)  # (S*K, n)
        out["rollout_l2_mm"] = l2(y_hat.reshape(-1, N_OUTPUTS), target)
        out["hold_rollout_l2_mm"] = l2(held, target)
        out["rollout_horizon"] = horizon
    out["free_run_l2_mm"] = free_run_l2(model, X, Y, t_index)
    return out


def free_run(model, X, Y, t_index) -> np.ndarray:
    """y_hat (M, n) [mm] of h run freely over each whole episode of the windows, as the
    controller's estimator runs.

    alpha starts from the measured positions at the episode's first window and is then
    fed the model's own predictions only; the sensors are read afresh every step. No
    motion capture after the start: this is how well the model knows where it is.
    """
    edges = np.concatenate([[0], np.nonzero(np.diff(t_index) != 1)[0] + 1, [len(t_index)]])
    return np.concatenate([rollout_loss(model, X, Y, np.array([a]), b - a,
                                        held_sensors=False)[1][0]
                           for a, b in zip(edges[:-1], edges[1:])])


def free_run_l2(model, X, Y, t_index) -> float:
    """L2 [mm] of ``free_run``: how well the model knows where it is."""
    return l2(free_run(model, X, Y, t_index), Y)


def l2(y_hat, y) -> float:
    """Mean Euclidean error [mm] between predictions and targets (M, n)."""
    return float(np.mean(np.sqrt(np.sum((y_hat - y) ** 2, axis=1))))


# ------------------------------------------------------------------------ cross-validation
def fold_blocks(n_rows: int, folds: int):
    """Expanding-window time-series split: (train rows, test rows) per fold.

    The rows are cut into folds+1 consecutive blocks; fold k trains on blocks 0..k-1 and
    tests on block k, so a model never sees the future of its test block.
    """
    if folds < 2:
        raise InputError(f"--folds {folds}: need at least 2 folds")
    edges = np.linspace(0, n_rows, folds + 2).astype(int)
    if np.any(np.diff(edges) < 2):
        raise InputError(f"--folds {folds}: too many for {n_rows} windows of data (each of "
                         f"the {folds + 1} blocks needs at least 2)")
    return [(np.arange(0, edges[k]), np.arange(edges[k], edges[k + 1]))
            for k in range(1, folds + 1)]


def check_data(architecture: str, dataset: Dataset, folds: int, cfg: TrainConfig):
    """The windows (X, Y, t_index) and fold blocks of ``train``; InputError before any
    training if the data cannot hold the folds, a rollout error per test block, or the
    fine-tuning rollouts of the first fold (which trains on the fewest rows)."""
    if architecture not in ARCHITECTURES:
        raise InputError(f"unknown model {architecture!r}: choose one of "
                         f"{', '.join(ARCHITECTURES)}")
    spec = ARCHITECTURES[architecture]
    X, Y, t_index = windows(dataset, spec["n_d"], spec["d_d"])
    blocks = fold_blocks(len(X), folds)
    if any(len(rollout_starts(t_index[te], EVAL_HORIZON)) == 0 for _, te in blocks):
        raise InputError(f"--folds {folds}: too many for {len(X)} windows of data (a test "
                         f"block holds no {EVAL_HORIZON} consecutive samples of one episode)")
    if rollout_terms(cfg):
        _rollout_rows(*_split(t_index[blocks[0][0]], cfg.val_fraction),
                      max(k for k, _ in rollout_terms(cfg)))
    return X, Y, t_index, blocks


def train(architecture: str, dataset: Dataset, folds: int = 10, cfg: TrainConfig | None = None,
          log=None):
    """Cross-validate, then train the model to ship on all the data.

    Returns (model, report). report["l2_mm"] = {"mean", "std", "folds"} is the paper's
    offline L2 error over the folds' test blocks; "rollout_l2_mm" and "free_run_l2_mm"
    are the errors the controller will see (``evaluate``), "hold_*" the persistence
    baseline. With rollout fine-tuning on, each fold is evaluated before it as well
    ("teacher_forced"), which measures whether the rollout training helps.
    """
    cfg = cfg or TrainConfig()
    X, Y, t_index, blocks = check_data(architecture, dataset, folds, cfg)
    after, before = [], []
    for k, (tr, te) in enumerate(blocks):
        label = f"fold {k + 1}/{folds}"
        fold_cfg = TrainConfig(**{**asdict(cfg), "seed": cfg.seed + k})
        model = RecursiveModel(architecture, seed=cfg.seed + k)
        fit(model, X[tr], Y[tr], t_index[tr],
            replace(fold_cfg, rollout_fresh_steps=0, rollout_held_steps=0), log, label)
        if rollout_terms(cfg):
            before.append(evaluate_windows(model, X[te], Y[te], t_index[te]))
            fine_tune(model, X[tr], Y[tr], t_index[tr], fold_cfg, log, label)
        after.append(evaluate_windows(model, X[te], Y[te], t_index[te]))
        if log:
            log(f"{label}: test L2 {after[-1]['l2_mm']:.3f} mm, {EVAL_HORIZON}-step rollout "
                f"{after[-1]['rollout_l2_mm']:.3f} mm, free run {after[-1]['free_run_l2_mm']:.3f}"
                f" mm")
    model = RecursiveModel(architecture, seed=cfg.seed)
    fit(model, X, Y, t_index, cfg, log, "final")
    report = {"model": architecture, "n_d": model.n_d, "d_d": model.d_d,
              "n_params": model.n_params, "flash_bytes": model.flash_bytes,
              "folds": folds, "samples": int(len(X)), "rollout_horizon": EVAL_HORIZON}
    for key in ("l2_mm", "rollout_l2_mm", "free_run_l2_mm", "hold_l2_mm", "hold_rollout_l2_mm"):
        report[key] = _stats([r[key] for r in after])
    if before:
        report["teacher_forced"] = {key: _stats([r[key] for r in before])
                                    for key in ("l2_mm", "rollout_l2_mm", "free_run_l2_mm")}
        for key in ("rollout_l2_mm", "free_run_l2_mm"):
            lowered = report[key]["mean"] < report["teacher_forced"][key]["mean"]
            report[f"rollout_training_lowers_{key[:-3]}"] = bool(lowered)
    report["config"] = asdict(cfg)
    return model, report


def _stats(values):
    values = [float(v) for v in values]
    return {"mean": float(np.mean(values)), "std": float(np.std(values)), "folds": values}
