"""ctdg_infer: counterfactual data generation for offline RL, from Python.

The Rust library of ctdg-infer on numpy arrays and MCAP files: `Counterfactual` (a model's
abduction and prediction on batches), `augment` (a dataset multiplied with counterfactual
transitions, as `ctdg-infer augment`), `Policy` (actions for states) and `eval` (rollouts in the
native environments, as `ctdg-infer eval`). See docs/PYTHON.md.

Errors: `OSError` (its errno's subclass, with `errno`, `strerror` and `filename`) for files,
`ValueError` for arguments that cannot work (ints outside the command line's bounds among them),
`ctdg_infer.Error` for everything else the library refuses; arrays of the wrong type or dtype
raise `TypeError`, of the wrong shape or layout `ValueError`, naming the expected and given values.
"""

import os
from typing import Any

import numpy as np
import numpy.typing as npt

__version__: str

_Path = str | os.PathLike[str]
_Floats = npt.NDArray[np.float32]

class Error(Exception):
    """A failure the ctdg-infer library reports: a model or dataset that breaks the contract, a
    damaged file, a model and dataset that disagree, a backend that cannot run. The message is
    the library's."""

class Prediction:
    """What `Counterfactual.generate` computed for a batch of B rows."""

    @property
    def cf_next_state(self) -> _Floats:
        """The counterfactual next frame s'_{t+1}: float32 [B, D], or [B, C, H, W] for images."""
    @property
    def cf_reward(self) -> _Floats:
        """The counterfactual reward r'_{t+1}: float32 [B]."""
    @property
    def cf_terminated(self) -> _Floats | None:
        """The probability that the counterfactual step terminates, float32 [B], when the model
        has the optional `cf_terminated` output; None otherwise."""

class Counterfactual:
    """A counterfactual model (contract §2.1: S-CTDG, WRe-CTDG or a dynamics model) on an engine.

    Opens the ONNX file, checks its declared interface against its contract metadata and builds
    the engine: `backend` as the command line's `--backend` (auto, ort, ort-cuda, ort-cpu, dense,
    tract), `threads` its `--threads` (default one per core), `ort_lib` its `--ort-lib` (default:
    `ORT_DYLIB_PATH`, else the onnxruntime wheel of this interpreter, then where the command line
    looks).
    """

    def __init__(self, path: _Path, backend: str = "auto", threads: int | None = None,
                 ort_lib: _Path | None = None) -> None: ...
    def generate(self, state: _Floats, next_state: _Floats, action: _Floats, cf_action: _Floats) -> Prediction:
        """Abduction and prediction for B transitions under counterfactual actions: for each
        row, the outcome had `cf_action` been taken in `state` instead of `action`, which led to
        `next_state`.

        All four are C-contiguous float32 numpy arrays (not masked ones) with the same B, read
        in place (not copied): `state` [B, N_S, D] (images [B, N_S * C, H, W], pixels in [0, 1]),
        `next_state` [B, D] (images [B, C, H, W]), `action` and `cf_action` [B, A] (discrete
        actions one-hot). The GIL is released while the engine runs; do not write to the inputs
        from another thread meanwhile. Returns a `Prediction` whose arrays are new (MemoryError
        where numpy cannot allocate them), filled from the engine's output a batch of augment's
        size at a time, so that any B runs in one batch's memory. A non-finite input value is
        refused (ValueError), and so is a non-finite output (ctdg_infer.Error), naming the row.
        """
    @property
    def metadata(self) -> dict[str, str]:
        """The model's `metadata_props`, all of them (the contract's `ctdg.*` keys among them)."""
    @property
    def input_shapes(self) -> dict[str, list[int]]:
        """The shapes `generate` takes after the batch: `state`, `next_state`, `action` and
        `cf_action`, as lists."""
    @property
    def backend(self) -> str:
        """The engine running the graph: `ort-cuda`, `ort-cpu`, `dense` or `tract`."""
    @property
    def backend_reason(self) -> str:
        """Which engine runs the graph and why, naming every engine `auto` passed over (the line
        the command line prints as `backend: ...`)."""

def augment(model: _Path | Counterfactual, src: _Path, dst: _Path, factor: int = 4, seed: int = 0, *, batch: int = 4096,
            frame_cache: int | None = None, backend: str = "auto", threads: int | None = None,
            ort_lib: _Path | None = None, progress: bool = False) -> dict[str, Any]:
    """Augments the MCAP dataset `src` with `model` into `dst`, as
    `ctdg-infer augment MODEL SRC -o DST` with the same options (thesis Algorithm 2):
    `factor - 1` counterfactual transitions per observed one, drawn by `seed`; the output is
    byte-identical to the command line's for the same arguments. The GIL is released for the
    whole run, so several threads augment at once (give each `threads=1` to keep them off each
    other's cores). `dst` appears only when complete; Ctrl-C (KeyboardInterrupt, on the main
    thread) stops the run at its next batch, and nothing is written.

    `model` is an ONNX file's path, opened for this call on `backend` (with `threads`, `ort_lib`),
    or a `Counterfactual` opened already, which many calls share (a worker augmenting many files
    loads its model once); its engine is then the one it was opened on, and `backend`,
    `threads` and `ort_lib` must be left unset. Calls sharing one take turns on it.

    Returns a dict: `output`, `observed`, `counterfactuals`, `records_copied`, `model_rows`
    (the rows the model computed: counterfactuals of a transition that drew the same discrete
    action share one), `seconds`, `backend`, and `backend_reason` (which engine and why).
    """

class Policy:
    """An exported policy (contract §2.2: D3QN or CQL for discrete actions, TD3 or TD3+BC for a box).

    Without `backend`, as in a controller: a single state runs on the dense engine when the graph
    is a chain of dense layers (no allocation per call), on tract otherwise, and batches on
    tract (on the dense engine in a build without tract), one thread. With `backend` (as `ctdg-infer eval --backend`), both run on that engine,
    with `threads` (default one) and `ort_lib` as the command line's flags.
    """

    def __init__(self, path: _Path, backend: str | None = None, threads: int | None = None,
                 ort_lib: _Path | None = None) -> None: ...
    def act(self, state: _Floats) -> int | _Floats:
        """The action for one state, a C-contiguous float32 array [N_S, D] (the last N_S frames,
        oldest first; an episode starts with its first frame repeated): an int for discrete
        actions (the argmax of the Q-values), otherwise a float32 array [A] as the graph computes
        it, not clipped (within the box for the policies python_train exports, whose tanh is
        scaled to it). Another thread's call on this policy is waited for without the GIL (do
        not write to `state` from another thread meanwhile)."""
    def act_batch(self, states: _Floats) -> npt.NDArray[np.int64] | _Floats:
        """Actions for B states, a C-contiguous float32 array [B, N_S, D]: int64 [B] for
        discrete actions, float32 [B, A] for a box (as `act`'s), the states run 65 536 at a time.
        The GIL is released while the engine runs (its first batch also builds the batched
        engine); do not write to `states` from another thread meanwhile."""
    @property
    def metadata(self) -> dict[str, str]:
        """The model's `metadata_props`, all of them (the contract's `ctdg.*` keys among them)."""
    @property
    def state_shape(self) -> tuple[int, int]:
        """The shape of one state, (N_S, D)."""
    @property
    def backend(self) -> str:
        """The engine behind `act`: `dense`, `tract`, `ort-cpu`..."""
    @property
    def backend_reason(self) -> str:
        """Why `act` runs on that engine."""

def eval(policy: _Path, data: _Path | None = None, *, env: str | None = None, episodes: int | None = None,
         parallel: int | None = None, seed: int | None = None, noise: str | None = None, backend: str | None = None,
         threads: int | None = None, ort_lib: _Path | None = None) -> dict[str, Any]:
    """Evaluates the policy at `policy`, as `ctdg-infer eval` with the same options. Online (no
    `data`): `episodes` rollouts (default 1000, at most 10 000 000) in the native environment
    `env` (acrobot or diabetes; default the policy's `ctdg.env`), `parallel` at once (default
    256) with the policy batched across them, under observation `noise` (`none` or `observation:normal:MEAN:STD`;
    default the policy's `ctdg.noise`); episode k depends only on `seed` (default 0) and k.
    Offline (`data`, an MCAP dataset): agreement with the logged actions, mean Q, action
    statistics; the rollouts' options are refused beside it (ValueError), as the command line
    refuses its flags. The GIL is released for the whole run; Ctrl-C (KeyboardInterrupt, on the
    main thread) stops it at its next batch.

    Returns the dict the command line's `--json` prints.
    """
