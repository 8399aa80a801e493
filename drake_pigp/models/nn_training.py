"""Training of equinox networks: minibatch Adam (DeLaN, the black-box MLP, PINNs/PINCs), then
optionally full-batch L-BFGS (the PINN/PINC refinement of Raissi et al. 2019 and Nicodemus et al.
2022).

One jitted call runs ``chunk`` epochs (``lax.scan`` over epochs and, inside, over minibatches), so
the Python loop only shuffles indices and updates the tqdm bar. Optimiser: ``optax.adamw``
(Adam with decoupled weight decay, the optimiser of DeLaN's JAX example). Each epoch visits a
seeded permutation of the samples in minibatches of ``minibatch`` and drops the incomplete last
one (as DeLaN's replay memory does); with fewer samples than ``minibatch`` the whole set is one
batch.

:func:`train_lbfgs` refines a model on the whole data set with ``optax.lbfgs`` (its zoom line
search), ``chunk`` iterations per jitted ``lax.scan`` call, keeping the iterate of the lowest
validation loss when validation data are given (early stopping with ``patience``), stopping when
the gradient norm falls below ``tolerance``. Deterministic: no randomness at all.
Never imports pydrake.
"""

from __future__ import annotations

import functools
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

jax.config.update("jax_enable_x64", True)

__all__ = ["train_adam", "train_lbfgs", "epoch_batches"]


@functools.lru_cache(maxsize=None)
def _adamw(learning_rate, weight_decay):
    """One optax transformation per setting (so the jitted step below is reused across fits)."""
    return optax.adamw(learning_rate=learning_rate, weight_decay=weight_decay)


def _loss_value(params, static, batch, aux, loss_fn):
    return loss_fn(eqx.combine(params, static), batch, aux)


_loss = eqx.filter_jit(_loss_value)


@eqx.filter_jit
def _run_chunk(params, static, opt_state, data, aux, idx, loss_fn, opt):
    """``idx.shape[0]`` epochs of AdamW steps, one per minibatch ``idx[e, b]``; the mean loss per epoch."""
    def step(carry, ib):
        p, s = carry
        loss, grads = jax.value_and_grad(_loss_value)(p, static, tuple(x[ib] for x in data), aux, loss_fn)
        updates, s = opt.update(grads, s, p)
        return (optax.apply_updates(p, updates), s), loss

    def epoch(carry, idx_epoch):
        carry, losses = jax.lax.scan(step, carry, idx_epoch)
        return carry, jnp.mean(losses)

    (params, opt_state), epoch_losses = jax.lax.scan(epoch, (params, opt_state), idx)
    return params, opt_state, epoch_losses


def epoch_batches(rng, num_samples, minibatch, num_epochs):
    """Index array (num_epochs, num_batches, batch) of seeded permutations, incomplete batches dropped."""
    batch = min(int(minibatch), int(num_samples))
    num_batches = num_samples // batch
    idx = np.stack([rng.permutation(num_samples)[: num_batches * batch] for _ in range(num_epochs)])
    return idx.reshape(num_epochs, num_batches, batch)


class _EarlyStopping:
    """The lowest validation loss seen and whether to stop (``patience`` checks without a gain).

    Shared by :func:`train_adam` and :func:`train_lbfgs`: ``check(loss, params, step)`` after each
    validation, ``best(params, step)`` at the end (the best parameters and their step when a
    finite validation loss was seen, else the last ones).
    """

    def __init__(self, patience):
        self.patience = patience
        self.loss, self.params, self.step = np.inf, None, 0
        self.checks_without_gain = 0

    def check(self, loss, params, step):
        """Record a validation ``loss``; ``True`` when training should stop."""
        if loss < self.loss:
            self.loss, self.params, self.step, self.checks_without_gain = loss, params, step, 0
        else:
            self.checks_without_gain += 1
        return self.patience is not None and self.checks_without_gain >= self.patience

    def best(self, params, step):
        if self.params is not None and np.isfinite(self.loss):
            return self.params, self.step
        return params, step


def train_adam(model, loss_fn, data, aux=(), *, seed=0, learning_rate=1e-4, weight_decay=1e-5, minibatch=512,
               epochs=1000, validation=None, patience=None, chunk=25, progress=True, desc="training"):
    """Minimise ``loss_fn(model, batch, aux)`` over minibatches of ``data`` with AdamW.

    Args:
      model: an equinox module (its inexact arrays are trained, everything else is static).
      loss_fn: ``loss_fn(model, batch, aux) -> scalar``, ``batch`` a tuple like ``data``; a
        module-level function, so that the jitted training step is compiled once per shape and
        reused across fits (the same holds for the optimiser, cached per setting).
      data: tuple of arrays with the samples along axis 0.
      aux: tuple of arrays passed to every ``loss_fn`` call (e.g. normalisation constants).
      seed: seeds the minibatch permutations.
      learning_rate, weight_decay: ``optax.adamw`` settings.
      minibatch: samples per minibatch.
      epochs: maximum number of epochs.
      validation: optional tuple like ``data``: its loss is evaluated every ``chunk`` epochs and the
        model of the lowest validation loss is returned (early stopping when ``patience`` is set).
      patience: stop after this many validation checks without improvement (``None``: never stop).
      chunk: epochs per jitted call (and between validation checks / progress updates).
      progress: show a tqdm progress bar.

    Returns:
      ``(model, info)``; ``info`` has ``epochs`` (run), ``train_loss`` (mean minibatch loss per
      epoch, a list), ``validation_loss`` (per check, a list, or ``None``), ``best_epoch``,
      ``stopped_early`` and ``train_s`` (wall time of the loop, compilation included).
    """
    from tqdm.auto import tqdm

    epochs, chunk = int(epochs), max(1, int(chunk))
    if epochs < 1:
        raise ValueError(f"epochs: expected a positive integer, found {epochs}")
    if patience is not None and validation is None:
        raise ValueError("patience: early stopping needs validation data, found validation=None")
    data = tuple(jnp.asarray(x) for x in data)
    aux = tuple(jnp.asarray(x) for x in aux)
    n = int(data[0].shape[0])
    opt = _adamw(float(learning_rate), float(weight_decay))
    params, static = eqx.partition(model, eqx.is_inexact_array)
    opt_state = opt.init(params)
    val = None if validation is None else tuple(jnp.asarray(x) for x in validation)

    rng = np.random.default_rng(seed)
    train_loss, val_hist = [], []
    early = _EarlyStopping(patience)
    stopped_early = False
    done = 0
    t0 = time.perf_counter()
    with tqdm(total=epochs, desc=desc, disable=not progress, leave=False) as bar:
        while done < epochs:
            k = min(chunk, epochs - done)
            idx = jnp.asarray(epoch_batches(rng, n, minibatch, k))
            params, opt_state, losses = _run_chunk(params, static, opt_state, data, aux, idx, loss_fn, opt)
            losses = np.asarray(losses)
            train_loss.extend(float(x) for x in losses)
            done += k
            bar.update(k)
            postfix = {"loss": f"{losses[-1]:.3e}"}
            if not np.all(np.isfinite(losses)):
                raise FloatingPointError(f"{desc}: the training loss became non-finite at epoch {done} "
                                         f"(learning_rate {learning_rate} too large?)")
            if val is not None:
                vl = float(_loss(params, static, val, aux, loss_fn))
                val_hist.append(vl)
                postfix["val"] = f"{vl:.3e}"
                if early.check(vl, params, done):
                    stopped_early = True
                    bar.set_postfix(postfix)
                    break
            bar.set_postfix(postfix)
    train_s = time.perf_counter() - t0
    params, best_epoch = early.best(params, done)
    info = {"epochs": done, "train_loss": train_loss, "validation_loss": val_hist if val is not None else None,
            "best_epoch": best_epoch, "stopped_early": stopped_early, "train_s": train_s}
    return eqx.combine(params, static), info


@functools.lru_cache(maxsize=None)
def _lbfgs(memory_size):
    return optax.lbfgs(memory_size=memory_size)


@eqx.filter_jit
def _run_lbfgs_chunk(params, static, opt_state, data, aux, num_steps, loss_fn, opt):
    """``num_steps`` L-BFGS iterations on the full batch; the loss and gradient norm per iteration."""
    def value_fn(p):
        return _loss_value(p, static, data, aux, loss_fn)

    value_and_grad = optax.value_and_grad_from_state(value_fn)

    def step(carry, _):
        p, s = carry
        value, grad = value_and_grad(p, state=s)
        updates, s = opt.update(grad, s, p, value=value, grad=grad, value_fn=value_fn)
        return (optax.apply_updates(p, updates), s), (value, optax.tree.norm(grad))

    (params, opt_state), (values, gnorms) = jax.lax.scan(step, (params, opt_state), None, length=num_steps)
    return params, opt_state, values, gnorms


def train_lbfgs(model, loss_fn, data, aux=(), *, iterations=500, memory_size=10, tolerance=1e-9,
                validation=None, patience=None, chunk=50, progress=True, desc="L-BFGS"):
    """Minimise ``loss_fn(model, data, aux)`` on the whole of ``data`` with ``optax.lbfgs``.

    The usual second stage after :func:`train_adam` for PINNs (Adam finds the basin, L-BFGS its
    bottom). Args as :func:`train_adam`; ``iterations`` is the maximum number of L-BFGS
    iterations, ``memory_size`` the number of curvature pairs kept, ``tolerance`` the gradient
    norm below which it stops, ``chunk`` iterations per jitted call (and between validation
    checks). A non-finite loss stops the refinement and returns the last finite iterate (the
    Adam result at worst): L-BFGS's line search can step into a region where the physics
    residual overflows, which must not lose the model.

    Returns:
      ``(model, info)``; ``info`` has ``iterations`` (run), ``loss`` (per iteration, a list),
      ``grad_norm`` (the last), ``validation_loss`` (per check or ``None``), ``best_iteration``,
      ``stopped_early``, ``converged`` and ``train_s``.
    """
    from tqdm.auto import tqdm

    iterations, chunk = int(iterations), max(1, int(chunk))
    if iterations < 1:
        raise ValueError(f"iterations: expected a positive integer, found {iterations}")
    if patience is not None and validation is None:
        raise ValueError("patience: early stopping needs validation data, found validation=None")
    data = tuple(jnp.asarray(x) for x in data)
    aux = tuple(jnp.asarray(x) for x in aux)
    val = None if validation is None else tuple(jnp.asarray(x) for x in validation)
    opt = _lbfgs(int(memory_size))
    params, static = eqx.partition(model, eqx.is_inexact_array)
    opt_state = opt.init(params)
    losses, val_hist = [], []
    early = _EarlyStopping(patience)
    last_finite = params
    done = 0
    stopped_early = converged = False
    gnorm = np.inf
    t0 = time.perf_counter()
    with tqdm(total=iterations, desc=desc, disable=not progress, leave=False) as bar:
        while done < iterations:
            k = min(chunk, iterations - done)
            new_params, new_state, values, gnorms = _run_lbfgs_chunk(params, static, opt_state, data, aux, k,
                                                                     loss_fn, opt)
            values, gnorms = np.asarray(values), np.asarray(gnorms)
            finite = np.isfinite(values) & np.isfinite(gnorms)
            if not finite.all():
                losses.extend(float(x) for x in values[: int(np.argmin(finite))])
                params = last_finite
                stopped_early = True
                break
            params, opt_state = new_params, new_state
            last_finite = params
            losses.extend(float(x) for x in values)
            done += k
            gnorm = float(gnorms[-1])
            bar.update(k)
            postfix = {"loss": f"{values[-1]:.3e}", "|g|": f"{gnorm:.1e}"}
            if val is not None:
                vl = float(_loss(params, static, val, aux, loss_fn))
                val_hist.append(vl)
                postfix["val"] = f"{vl:.3e}"
                if early.check(vl, params, done):
                    stopped_early = True
                    bar.set_postfix(postfix)
                    break
            bar.set_postfix(postfix)
            if gnorm < tolerance:
                converged = True
                break
    train_s = time.perf_counter() - t0
    params, best_iteration = early.best(params, done)
    info = {"iterations": done, "loss": losses, "grad_norm": gnorm,
            "validation_loss": val_hist if val is not None else None, "best_iteration": best_iteration,
            "stopped_early": stopped_early, "converged": converged, "train_s": train_s}
    return eqx.combine(params, static), info
