"""Datasets of rigid-body samples ``(q, v, vdot, tau)``: validated arrays, npz/CSV I/O, DeLaN loader.

A :class:`Dataset` holds ``n`` samples of an ``N``-DoF system, each a row of

* ``q``    generalized positions [rad or m],
* ``v``    generalized velocities [rad/s or m/s],
* ``vdot`` generalized accelerations [rad/s² or m/s²],
* ``tau``  generalized forces [N·m or N], convention ``tau = M vdot + C v + g (+ tau_f)``.

Arrays are checked on construction (2-D, the same ``(n, N)`` shape, finite); a wrong input gets a
``ValueError`` naming the argument, the expected and the found. Saved files load back bit-exactly
(npz stores float64 as is; CSV writes ``repr``-exact ``%.17g``).

:func:`load_delan_character` reads ``shared/data/delan_character.npz`` (Deep Lagrangian Networks'
character data set, MIT licence): 20 characters drawn by a simulated 2-DoF arm, concatenated, with
per-character slices given by ``offsets``; the DeLaN protocol tests on ``'e'``, ``'q'``, ``'v'``
and trains on the other 17 characters (:data:`DELAN_TEST_CHARACTERS`).
"""

from __future__ import annotations

import csv
import io
import pathlib
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "Dataset",
    "DelanSplit",
    "DELAN_TEST_CHARACTERS",
    "check_samples",
    "load_delan_character",
]

DELAN_TEST_CHARACTERS = ("e", "q", "v")
_FIELDS = ("q", "v", "vdot", "tau")
_NPZ_FORMAT = "drake_pigp.Dataset/1"


def check_samples(name: str, x, num_dof: int | None = None, num_samples: int | None = None) -> np.ndarray:
    """Return ``x`` as a float64 ``(n, N)`` array or raise a ``ValueError`` naming ``name``.

    ``num_dof`` / ``num_samples`` (if given) are the expected ``N`` and ``n``.
    """
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise TypeError(f"{name}: expected a numeric array, found {type(x).__name__} ({err})") from None
    if arr.ndim != 2:
        exp = f"(n, {num_dof})" if num_dof is not None else "(n, N)"
        raise ValueError(f"{name}: expected a 2-D array of shape {exp}, found shape {arr.shape}")
    if num_dof is not None and arr.shape[1] != num_dof:
        raise ValueError(f"{name}: expected {num_dof} columns (degrees of freedom), found shape {arr.shape}")
    if num_samples is not None and arr.shape[0] != num_samples:
        raise ValueError(f"{name}: expected {num_samples} rows (samples), found shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(f"{name}: expected finite values, found {arr[tuple(bad)]} at index {tuple(int(b) for b in bad)}")
    return arr


@dataclass(frozen=True)
class Dataset:
    """``n`` samples ``(q, v, vdot, tau)`` of an ``N``-DoF system; every array ``(n, N)`` float64.

    ``extras`` holds optional per-sample arrays with a leading axis of length ``n`` (for example the
    ground-truth ``mass_matrix`` (n, N, N) of a simulated data set); they are carried through
    :meth:`subset` and the npz round trip (CSV stores only the four sample arrays).
    """

    q: np.ndarray
    v: np.ndarray
    vdot: np.ndarray
    tau: np.ndarray
    extras: dict = field(default_factory=dict)

    def __post_init__(self):
        q = check_samples("q", self.q).copy()  # own copies: they are made read-only below
        n, N = q.shape
        if n < 1:
            raise ValueError("q: expected at least one sample, found 0 rows")
        object.__setattr__(self, "q", q)
        for name in _FIELDS[1:]:
            object.__setattr__(self, name, check_samples(name, getattr(self, name), N, n).copy())
        extras = {}
        for key, val in dict(self.extras).items():
            arr = np.asarray(val)
            if arr.ndim < 1 or arr.shape[0] != n:
                raise ValueError(f"extras[{key!r}]: expected a leading axis of length {n}, found shape {arr.shape}")
            extras[str(key)] = arr
        object.__setattr__(self, "extras", extras)
        for arr in (self.q, self.v, self.vdot, self.tau):
            arr.setflags(write=False)

    # --- shape -------------------------------------------------------------------------------
    @property
    def num_samples(self) -> int:
        return self.q.shape[0]

    @property
    def num_dof(self) -> int:
        return self.q.shape[1]

    def __len__(self):
        return self.num_samples

    def arrays(self):
        """``(q, v, vdot, tau)`` — the arguments of ``LagrangianGP.fit``."""
        return self.q, self.v, self.vdot, self.tau

    def subset(self, index) -> "Dataset":
        """The samples at ``index`` (a slice, integer array or boolean mask)."""
        idx = np.arange(self.num_samples)[index]
        return Dataset(self.q[idx], self.v[idx], self.vdot[idx], self.tau[idx],
                       {k: a[idx] for k, a in self.extras.items()})

    def subsample(self, every: int) -> "Dataset":
        """Every ``every``-th sample (``every`` ≥ 1)."""
        if int(every) != every or every < 1:
            raise ValueError(f"every: expected a positive integer, found {every!r}")
        return self.subset(slice(None, None, int(every)))

    def concatenate(self, other: "Dataset") -> "Dataset":
        if other.num_dof != self.num_dof:
            raise ValueError(f"other: expected {self.num_dof} DoF, found {other.num_dof}")
        keys = set(self.extras) & set(other.extras)
        return Dataset(*(np.concatenate([a, b]) for a, b in zip(self.arrays(), other.arrays())),
                       {k: np.concatenate([self.extras[k], other.extras[k]]) for k in keys})

    # --- from a simulation's logs ---------------------------------------------------------------
    @classmethod
    def from_logs(cls, state_log, vdot_log, tau_log, *, every: int = 1, skip: float = 0.0) -> "Dataset":
        """Samples from Drake ``VectorLog``s (``LogVectorOutput(...).FindLog(context)``).

        ``state_log`` records ``x = [q; v]`` (2N rows), ``vdot_log`` the accelerations (N rows, e.g.
        ``MultibodyPlant``'s ``generalized_acceleration`` port) and ``tau_log`` the applied
        generalized forces (N rows). Each log is an object with ``data()`` — an array with one
        *column* per sample, as Drake stores it — and ``sample_times()``; all three must share
        their sample times (loggers of one diagram with the same publish period do). ``skip``
        drops the samples before that time (e.g. an initial transient), ``every`` keeps every
        ``every``-th sample after it. Nothing here imports pydrake: any object with those two
        methods works.
        """
        logs = {"state_log": state_log, "vdot_log": vdot_log, "tau_log": tau_log}
        data, times = {}, None
        for name, log in logs.items():
            if not (callable(getattr(log, "data", None)) and callable(getattr(log, "sample_times", None))):
                raise TypeError(f"{name}: expected a Drake VectorLog (an object with data() and sample_times()), "
                                f"found {type(log).__name__}")
            d = np.asarray(log.data(), dtype=float)
            t = np.asarray(log.sample_times(), dtype=float)
            if d.ndim != 2 or d.shape[1] != t.shape[0]:
                raise ValueError(f"{name}: expected data() of shape (size, {t.shape[0]}) for {t.shape[0]} sample "
                                 f"times, found {d.shape}")
            if times is None:
                times = t
            elif t.shape != times.shape or not np.array_equal(t, times):
                raise ValueError(f"{name}: expected the sample times of state_log ({times.shape[0]} samples), "
                                 f"found {t.shape[0]} different ones; log all three with the same period")
            data[name] = d.T
        N = data["vdot_log"].shape[1]
        if data["state_log"].shape[1] != 2 * N or data["tau_log"].shape[1] != N:
            raise ValueError(f"state_log, tau_log: expected 2N = {2 * N} state rows and N = {N} torque rows "
                             f"(N from vdot_log), found {data['state_log'].shape[1]} and {data['tau_log'].shape[1]}")
        if int(every) != every or every < 1:
            raise ValueError(f"every: expected a positive integer, found {every!r}")
        keep = np.flatnonzero(times >= skip)[:: int(every)]
        if keep.size == 0:
            raise ValueError(f"skip: expected a time before the last sample ({times[-1]} s), found {skip}")
        x = data["state_log"][keep]
        return cls(x[:, :N], x[:, N:], data["vdot_log"][keep], data["tau_log"][keep])

    # --- I/O -----------------------------------------------------------------------------------
    def save_npz(self, path) -> None:
        """Write an ``.npz`` (float64 as is, so :meth:`load_npz` gives back identical arrays)."""
        arrays = {name: getattr(self, name) for name in _FIELDS}
        arrays.update({f"extra__{k}": a for k, a in self.extras.items()})
        np.savez(path, format=np.array(_NPZ_FORMAT), **arrays)

    @classmethod
    def load_npz(cls, path) -> "Dataset":
        try:
            with np.load(path, allow_pickle=False) as data:
                contents = {k: data[k] for k in data.files}
        except Exception as err:  # OSError, zipfile.BadZipFile, a pickle refused, ...
            raise ValueError(f"path: {path} is corrupt or not an npz file ({type(err).__name__}: {err})") from None
        if "format" not in contents or str(contents["format"]) != _NPZ_FORMAT:
            raise ValueError(f"path: {path} is not a drake_pigp Dataset file "
                             f"(expected format tag {_NPZ_FORMAT!r})")
        missing = [f for f in _FIELDS if f not in contents]
        if missing:
            raise ValueError(f"path: {path} lacks the arrays {missing}")
        arrays = [contents[f] for f in _FIELDS]
        extras = {k[len("extra__"):]: a for k, a in contents.items() if k.startswith("extra__")}
        return cls(*arrays, extras)

    def save_csv(self, path) -> None:
        """Write a CSV with a header ``q0,...,v0,...,vdot0,...,tau0,...``; ``%.17g`` is exact for float64."""
        N = self.num_dof
        header = [f"{name}{i}" for name in _FIELDS for i in range(N)]
        table = np.hstack(self.arrays())
        with open(path, "w", newline="") as f:
            f.write(",".join(header) + "\n")
            np.savetxt(f, table, delimiter=",", fmt="%.17g")

    @classmethod
    def load_csv(cls, path) -> "Dataset":
        text = pathlib.Path(path).read_text()
        lines = text.splitlines()
        if not lines:
            raise ValueError(f"path: {path} is empty, expected a header line")
        header = next(csv.reader([lines[0]]))
        ncol = len(header)
        if ncol == 0 or ncol % 4:
            raise ValueError(f"path: {path} header has {ncol} columns, expected 4 N (q, v, vdot, tau)")
        N = ncol // 4
        expected = [f"{name}{i}" for name in _FIELDS for i in range(N)]
        if header != expected:
            raise ValueError(f"path: {path} header {header[:4]}... is not the Dataset header {expected[:4]}...")
        try:
            table = np.loadtxt(io.StringIO("\n".join(lines[1:])), delimiter=",", ndmin=2, dtype=np.float64)
        except ValueError as err:
            raise ValueError(f"path: {path} has a malformed row ({err})") from None
        if table.shape[1] != ncol:
            raise ValueError(f"path: {path} rows have {table.shape[1]} columns, header {ncol}")
        return cls(*(table[:, k * N:(k + 1) * N] for k in range(4)))

    def __eq__(self, other):
        if not isinstance(other, Dataset):
            return NotImplemented
        return (all(np.array_equal(a, b) for a, b in zip(self.arrays(), other.arrays()))
                and self.extras.keys() == other.extras.keys()
                and all(np.array_equal(self.extras[k], other.extras[k]) for k in self.extras))

    __hash__ = None

    def __repr__(self):
        return f"Dataset(num_samples={self.num_samples}, num_dof={self.num_dof}, extras={sorted(self.extras)})"


@dataclass(frozen=True)
class DelanSplit:
    """The DeLaN character data set split by its own protocol.

    ``train`` / ``test`` carry the ground truth as ``extras``: ``"m"`` (= M vdot), ``"c"`` (= C v),
    ``"g"``, ``"mass_matrix"`` (n, 2, 2), ``"t"`` and ``"label"`` (the character of each sample).
    ``characters`` maps every label to its own :class:`Dataset`.
    """

    train: Dataset
    test: Dataset
    characters: dict
    test_characters: tuple


_DELAN_KEYS = ("labels", "offsets", "t", "qp", "qv", "qa", "tau", "m", "c", "g", "mass_matrix")


def load_delan_character(path, test_characters=DELAN_TEST_CHARACTERS) -> DelanSplit:
    """Load ``delan_character.npz`` and split it: test on ``test_characters``, train on the rest.

    Per-character arrays are the slices ``offsets[i]:offsets[i+1]`` of the concatenated arrays.
    """
    try:
        data = np.load(path, allow_pickle=False)
    except Exception as err:
        raise ValueError(f"path: could not read {path} as an npz file ({type(err).__name__}: {err})") from None
    with data:
        missing = [k for k in _DELAN_KEYS if k not in data.files]
        if missing:
            raise ValueError(f"path: {path} is not the DeLaN character set, it lacks {missing}")
        d = {k: data[k] for k in _DELAN_KEYS}
    labels = [str(s) for s in d["labels"]]
    offsets = np.asarray(d["offsets"], dtype=int)
    n = d["qp"].shape[0]
    if offsets.shape != (len(labels) + 1,) or offsets[0] != 0 or offsets[-1] != n or np.any(np.diff(offsets) <= 0):
        raise ValueError(f"path: offsets {offsets} do not partition the {n} samples into {len(labels)} characters")
    for ch in test_characters:
        if ch not in labels:
            raise ValueError(f"test_characters: {ch!r} is not among the labels {labels}")
    sample_label = np.empty(n, dtype="<U1")
    for i, ch in enumerate(labels):
        sample_label[offsets[i]:offsets[i + 1]] = ch
    extras = {"m": d["m"], "c": d["c"], "g": d["g"], "mass_matrix": d["mass_matrix"], "t": d["t"],
              "label": sample_label}
    full = Dataset(d["qp"], d["qv"], d["qa"], d["tau"], extras)
    characters = {ch: full.subset(slice(offsets[i], offsets[i + 1])) for i, ch in enumerate(labels)}
    is_test = np.isin(sample_label, list(test_characters))
    return DelanSplit(train=full.subset(~is_test), test=full.subset(is_test), characters=characters,
                      test_characters=tuple(test_characters))
